"""Regenerate ``docs/reproduction_table.md``: the measured Table 1 beside the paper's.

    python benchmarks/docs_table.py --db runs.db --out docs/reproduction_table.md

(``make docs-table``). The file records when and where it was generated, the commit
of the checkout, the command, every run it reports (with its own commit, the
``difftetris eval`` command that reproduces it and its stored config hash, which that
command replays: ``tests/test_doc_commands.py`` checks it), the table with
``--compare-paper``, and the decision-regret analysis. Every figure comes from the
registry's episodes and decisions rows (see ``difftetris_cli/analysis/table.py`` for the
definitions).

    python benchmarks/docs_table.py --correct --out docs/reproduction_table.md

rewrites only the runs table of a file written earlier, where the registry is not at hand:
each command as this version's ``eval_command`` writes the config it records and the
config hash this version gives that config. A command that names no denoiser ran the
default of its run's commit, which must then have shipped one denoiser only (``v1``).
"""

from __future__ import annotations

import argparse
import datetime as dt
import json
import os
import platform
import shlex
import sys
from pathlib import Path

from difftetris_cli.analysis import formats as FM
from difftetris_cli.analysis import statistics as ST
from difftetris_cli.analysis import table as TB
from difftetris_cli.errors import UserError
from difftetris_cli.evaluation.config import EvalConfig, resolve_checkpoints, validate
from difftetris_cli.evaluation.config import eval_command as config_command
from difftetris_cli.runs.machine import cpu_label
from difftetris_cli.runs.registry import Registry, config_hash, git_commit

RUNS_HEADERS = ("Configuration", "Run", "Status", "Started (UTC)", "Finished (UTC)", "Commit",
                "Command", "Config hash")


def eval_command(run: dict) -> str:
    """The ``difftetris eval`` command line a run's stored config describes (its denoiser
    named, the options of its architecture only)."""
    return config_command(EvalConfig.from_dict(json.loads(run["config"] or "{}")))


def runs_table(runs: list[dict]) -> str:
    cells = []
    for run in runs:
        commit = (run["git_commit"] or "unknown")[:12]
        cells.append([FM.display_name(run), f"`{run['run_id']}`", run["status"],
                      run["started_at"] or "—", run["finished_at"] or "—", f"`{commit}`",
                      f"`{eval_command(run)}`", f"`{run['config_hash']}`"])
    return markdown_table(RUNS_HEADERS, cells)


def markdown_table(headers, cells) -> str:
    lines = ["| " + " | ".join(headers) + " |", "|" + "|".join("---" for _ in headers) + "|"]
    lines += ["| " + " | ".join(c.replace("|", "\\|") for c in row) + " |" for row in cells]
    return "\n".join(lines) + "\n"


# ---------------------------------------------------------------- --correct
class _Built(Exception):
    """Raised where ``eval`` would play: carries the config the CLI built."""


def config_of_command(command: str) -> EvalConfig:
    """The config ``difftetris eval`` builds from ``command`` (the CLI's own parsing, caught
    where it would call ``evaluate``), validated and its checkpoints resolved as ``evaluate``
    does before it registers a run."""
    from unittest import mock

    from difftetris_cli.cli import app
    from difftetris_cli.evaluation import runner

    def built(cfg, db, resume=None):
        raise _Built(cfg)

    words = shlex.split(command)
    if words[:2] != ["difftetris", "eval"]:
        raise UserError(f"not an eval command: {command}")
    with mock.patch.object(runner, "evaluate", built):
        try:
            app(args=words[1:], standalone_mode=False, prog_name="difftetris")
        except _Built as exc:
            cfg = exc.args[0]
        else:
            raise UserError(f"the command does not parse: {command}")
    validate(cfg)
    resolve_checkpoints(cfg)
    return cfg


def _only_v1_shipped(commit: str) -> bool:
    """Whether the checkout at ``commit`` shipped one denoiser only (no v2 file)."""
    import subprocess

    def has(path: str) -> bool:
        return subprocess.run(["git", "cat-file", "-e", f"{commit}:{path}"],
                              capture_output=True).returncode == 0

    return (has("difftetris_cli/weights/denoiser.safetensors")
            and not has("difftetris_cli/weights/denoiser_v2.safetensors"))


def _cells(line: str) -> list[str]:
    import re

    return [c.strip() for c in re.split(r"(?<!\\)\|", line.strip())[1:-1]]


def correct(text: str, argv: list[str]) -> str:
    """``text`` with its runs table rewritten from the configs its commands record."""
    head, sep, runs = text.partition("\n## Runs\n")
    if not sep:
        raise UserError("the file has no '## Runs' table")
    lines = [ln for ln in runs.splitlines() if ln.startswith("|")]
    header = _cells(lines[0])
    cells = []
    for line in lines[2:]:
        row = dict(zip(header, (c.replace("\\|", "|") for c in _cells(line)), strict=True))
        command = row["Command"].strip("`")
        if "--denoiser" not in shlex.split(command):
            commit = row["Commit"].strip("`")
            if not _only_v1_shipped(commit):
                raise UserError(f"{row['Configuration']}: the command names no denoiser and "
                                f"commit {commit} is not one that shipped v1 alone")
            command += " --denoiser v1"
        cfg = config_of_command(command)
        cells.append([*(row[h] for h in RUNS_HEADERS[:6]), f"`{config_command(cfg)}`",
                      f"`{config_hash(cfg.hash_dict())}`"])
    command = shlex.join(["python", "benchmarks/docs_table.py", *argv])
    note = (f"- Corrected: {_now()}, by `{command}`: the registry was not at hand, so the "
            "runs table below was rewritten from the "
            "configs its commands recorded (a command that named no denoiser ran its "
            "commit's only one, v1); the figures are the runs'. Config hash: the hash this "
            "version gives that config, which the command replays (tests/test_doc_commands.py)")
    head_lines = [ln for ln in head.splitlines() if not ln.startswith("- Corrected:")]
    at = max(i for i, ln in enumerate(head_lines) if ln.startswith("- ")) + 1
    head_lines.insert(at, note)
    return "\n".join(head_lines) + "\n" + sep + "\n" + markdown_table(RUNS_HEADERS, cells)


def _now() -> str:
    return dt.datetime.now(dt.UTC).isoformat(timespec="seconds").replace("+00:00", "Z")


def figures_section(out: Path) -> list[str]:
    """Links to the figures of ``make figures`` when they sit in ``figures/`` beside ``out``."""
    from difftetris_cli.analysis.figures import FIGURE_NAMES

    present = [n for n in FIGURE_NAMES if (out.parent / "figures" / n).is_file()]
    if not present:
        return []
    lines = ["## Figures", "", "Regenerate with `make figures` (`difftetris report --figures "
             "docs/figures`).", ""]
    lines += [f"![{n[:-4].replace('_', ' ')}](figures/{n})" for n in present]
    return lines + [""]


def render(db: str, argv: list[str], out: Path | None = None) -> str:
    with Registry(db, create=False) as registry:
        runs = TB.select_runs(registry)
        rows = TB.table_rows(registry, runs)
        regret = [TB.regret_row(registry, r) for r in runs]
    now = _now()
    command = shlex.join(["python", "benchmarks/docs_table.py", *argv])
    return "\n".join([
        "<!-- Generated by benchmarks/docs_table.py (make docs-table); do not edit by hand. -->",
        "# Table 1, measured",
        "",
        f"- Generated: {now}",
        f"- Machine (that regenerated this file): {platform.platform()}, {cpu_label()}, "
        f"{os.cpu_count()} CPU cores, Python {platform.python_version()}",
        f"- Commit of the checkout: `{git_commit() or 'unknown'}` (each run's own commit is "
        "in the runs table below)",
        f"- Command: `{command}`; the rows were measured with `make table` "
        "(one `difftetris eval` per row, listed below)",
        f"- Registry: `{db}`, the latest complete eval run of each label",
        "",
        "Rows marked *(paper)* are the paper's published Table 1 (hard-coded reference data, "
        "not measured here; its Regret>10 % is quoted from the paper's §5.3 text and its "
        "Lat-norm derived from its Mean and ms/dec). 95% CI: percentile bootstrap of the "
        f"mean over episodes, {ST.BOOTSTRAP_RESAMPLES} resamples, seed {ST.BOOTSTRAP_SEED}. "
        "IQM: mean of the scores left after dropping floor(n/4) from each end.",
        "",
        FM.format_table(rows, "markdown", compare_paper=True),
        "## Decision regret (paper §5.3)",
        "",
        "Regret = max rollout score over usable candidates minus the chosen one's. Q1-Q4: "
        "mean regret by episode-progress quartile; Spearman: mean rank correlation between "
        "critic values and rollout scores over each decision's candidates.",
        "",
        FM.format_regret(regret, "markdown"),
        *(figures_section(out) if out is not None else []),
        "## Runs",
        "",
        runs_table(runs),
    ])


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--db", default="runs.db", help="Run registry (default: runs.db).")
    parser.add_argument("--out", default="docs/reproduction_table.md",
                        help="Markdown file to write (default: docs/reproduction_table.md).")
    parser.add_argument("--correct", action="store_true",
                        help="Rewrite only the runs table of --out from the configs its "
                        "commands record (no registry needed).")
    args = parser.parse_args(argv)
    try:
        out = Path(args.out)
        if not out.parent.exists():
            raise UserError(f"--out {out}: folder {out.parent} does not exist")
        if args.correct:
            if not out.is_file():
                raise UserError(f"--out {out}: no such file to correct")
            text = correct(out.read_text(), argv)
        else:
            text = render(args.db, argv, out)
    except UserError as exc:
        print(f"Error: {exc}", file=sys.stderr)
        return 2
    out.write_text(text)
    print(f"wrote {out}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
