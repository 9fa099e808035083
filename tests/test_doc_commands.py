"""Every ``difftetris ...`` command that README.md and docs/*.md print parses with the real
Typer app (nothing is run): an unknown option, a value of the wrong type, a missing
argument or a command that does not exist fails, naming the file and line.

Commands are read from fenced and indented code blocks (``\\`` continues a line, ``#``
starts a comment, a leading ``$ `` is a prompt) and from inline code spans (which may wrap
over a line break). Placeholders parse as a value: an upper-case word (``RUN_ID``, ``N``,
``PATH``), a ``<description>``, ``[--opt VALUE]`` (optional syntax: parsed as given) and
``...`` (more options: dropped).

docs/reproduction_table.md's row commands go further: each names its checkpoint
(``--denoiser``), and the config the CLI builds from it (the very ``EvalConfig`` that
``eval`` would hand to ``evaluate``, checkpoints resolved to their sha256) hashes to the
config hash the doc prints beside it, so a row command runs the model and options the
figures were measured with. ``shared/tools/doc_commands.py`` checks option names only.
"""

from __future__ import annotations

import importlib.util
import re
import shlex
from dataclasses import dataclass

import pytest
import typer
import typer.main
from helpers import ROOT, run_cli

from difftetris_cli.cli import app

try:  # typer >= 0.20 vendors its own click (as cli/app.py)
    from typer._click import exceptions as click_exc
except ImportError:  # pragma: no cover - older typer
    from click import exceptions as click_exc

DOCS = [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]
TABLE = ROOT / "docs" / "reproduction_table.md"
PLACEHOLDER = re.compile(r"^[A-Z][A-Z0-9_]*$")
"""A value written as its meaning (``RUN_ID``, ``N``, ``K``): parsed as a value."""
FENCE = re.compile(r"^\s*(```|~~~)")
PROGRAM = re.compile(r"(?:^|(?<=[\s;&|(]))(?:\S*/)?difftetris(?=\s|$)")


@dataclass
class Command:
    file: str
    line: int
    text: str  # as the doc prints it (continuations joined)

    def __str__(self) -> str:
        return f"{self.file}:{self.line}: {self.text}"


def _commands_in(code: str) -> list[str]:
    """The ``difftetris`` commands in one shell line (a prompt, env assignments, ``&&``,
    pipes and comments around them)."""
    return [code[m.start():] for m in PROGRAM.finditer(code)]


def extract(text: str, name: str) -> list[Command]:
    """Every ``difftetris`` command of one markdown file, with the line it starts on."""
    out: list[Command] = []
    lines = text.splitlines()
    fenced, i = False, 0
    prose: list[tuple[int, str]] = []  # the current paragraph, for inline spans

    def flush_prose() -> None:
        if not prose:
            return
        para = "\n".join(t for _, t in prose)
        starts = [0]
        for _, t in prose:
            starts.append(starts[-1] + len(t) + 1)
        for m in re.finditer(r"(`+)(.+?)\1", para, re.DOTALL):
            span = m.group(2).strip().replace("\n", " ").replace("\\|", "|")
            if re.match(r"(?:\S*/)?difftetris\s+\S", span):
                row = next(k for k in range(len(prose)) if starts[k + 1] > m.start())
                out.append(Command(name, prose[row][0], span))
        prose.clear()

    while i < len(lines):
        line = lines[i]
        if FENCE.match(line):
            flush_prose()
            fenced = not fenced
            i += 1
            continue
        indented = not fenced and line.startswith(("    ", "\t")) and not prose
        if fenced or indented:
            start, code = i + 1, line.strip()
            while code.endswith("\\") and i + 1 < len(lines):
                i += 1
                code = code[:-1] + " " + lines[i].strip()
            out += [Command(name, start, c) for c in _commands_in(code)]
        elif line.strip():
            prose.append((i + 1, line))
        else:
            flush_prose()
        i += 1
    flush_prose()
    return out


def argv_of(command: str) -> list[str]:
    """The arguments after ``difftetris``: the shell's words up to the end of the command
    (a comment, ``&&``, ``|``, ``;``), placeholders made values, ``...`` dropped."""
    text = re.sub(r"<[^<>]*>", "X", command)  # <a registry with ...>
    text = re.sub(r"\[(--[^\[\]]*)\]", r"\1", text)  # [--address ADDR]
    lexer = shlex.shlex(text, posix=True, punctuation_chars=True)
    lexer.whitespace_split = True
    words = []
    for word in lexer:
        if word and set(word) <= set(";&|()<>"):
            break
        words.append(word)
    assert re.fullmatch(r"(?:\S*/)?difftetris", words[0]), command
    args = []
    for word in words[1:]:
        if word in ("...", "…"):
            continue
        args.append("1" if PLACEHOLDER.match(word) else word)
    return args


def parse(args: list[str]):
    """Parse ``difftetris ARGS`` with the real app, running nothing; the subcommand's
    click context (its ``params``), or a ``UsageError`` (unknown option, bad value, ...)."""
    group = typer.main.get_command(app)
    with group.make_context("difftetris", list(args)) as ctx:
        name, *rest = [*ctx._protected_args, *ctx.args] if hasattr(ctx, "_protected_args") \
            else ctx.args
        command = group.get_command(ctx, name)
        if command is None:
            raise click_exc.UsageError(f"no such command {name!r}")
        return command.make_context(name, rest, parent=ctx)


def problems(commands: list[Command]) -> list[str]:
    """One line per command that does not parse."""
    bad = []
    for cmd in commands:
        try:
            parse(argv_of(cmd.text))
        except typer.Exit:  # --help
            continue
        except (click_exc.UsageError, ValueError, AssertionError) as exc:
            message = exc.format_message() if hasattr(exc, "format_message") else str(exc)
            bad.append(f"{cmd}: {message}")
    return bad


def all_commands() -> list[Command]:
    return [c for f in DOCS for c in extract(f.read_text(), str(f.relative_to(ROOT)))]


def test_every_documented_command_parses():
    commands = all_commands()
    files = {c.file for c in commands}
    assert len(commands) > 80 and {"README.md", "docs/cluster.md",
                                   "docs/reproduction_table.md"} <= files
    assert problems(commands) == []


# ------------------------------------------------------------------ the reproduction table
class Captured(Exception):
    def __init__(self, cfg):
        self.cfg = cfg


def row_config(command: str, monkeypatch):
    """The ``EvalConfig`` ``eval`` builds from ``command`` (parsed by the real CLI and
    caught where ``evaluate`` would play it), validated and its checkpoints resolved as
    ``evaluate`` does before it registers a run."""
    from difftetris_cli.evaluation import config as C
    from difftetris_cli.evaluation import runner

    def capture(cfg, db, resume=None):
        raise Captured(cfg)

    monkeypatch.setattr(runner, "evaluate", capture)
    with pytest.raises(Captured) as caught:
        app(args=argv_of(command), standalone_mode=False, prog_name="difftetris")
    cfg = caught.value.cfg
    C.validate(cfg)
    C.resolve_checkpoints(cfg)
    return cfg


def table_rows(text: str) -> list[dict[str, str]]:
    """The rows of the ``## Runs`` table, by header (code quotes and ``\\|`` undone)."""
    section = text.split("\n## Runs\n", 1)[1]
    lines = [ln for ln in section.splitlines() if ln.startswith("|")]
    split = lambda ln: [c.strip() for c in re.split(r"(?<!\\)\|", ln.strip())[1:-1]]  # noqa: E731
    header = split(lines[0])
    rows = []
    for ln in lines[2:]:
        cells = [c.replace("\\|", "|").strip("`") for c in split(ln)]
        rows.append(dict(zip(header, cells, strict=True)))
    return rows


def row_problems(text: str, monkeypatch) -> list[str]:
    from difftetris_cli.runs.registry import config_hash

    rows = table_rows(text)
    if not rows:
        return ["no runs in the table"]
    bad = []
    for row in rows:
        command, printed = row["Command"], row.get("Config hash")
        args = argv_of(command)
        if args[:1] != ["eval"] or "--denoiser" not in args:
            bad.append(f"{row['Configuration']}: the command does not name its checkpoint "
                       f"(--denoiser): {command}")
            continue
        digest = config_hash(row_config(command, monkeypatch).hash_dict())
        if printed != digest:
            bad.append(f"{row['Configuration']}: the command's config hashes to {digest}, "
                       f"the doc prints {printed}")
    return bad


def test_every_row_command_names_its_checkpoint_and_replays_its_hash(monkeypatch):
    text = TABLE.read_text()
    assert len(table_rows(text)) == 8
    assert row_problems(text, monkeypatch) == []


# ------------------------------------------------------------------ the checks catch
def test_a_wrong_flag_in_the_cluster_doc_fails():
    text = (ROOT / "docs" / "cluster.md").read_text()
    line = "difftetris eval --backend ray --workers 2 --K 16 --H 4 --episodes 8"
    assert line in text
    assert problems(extract(text, "docs/cluster.md")) == []
    planted = text.replace(line, line.replace("--workers", "--worker"))
    found = problems(extract(planted, "docs/cluster.md"))
    assert len(found) == 1 and "--worker" in found[0] and "docs/cluster.md:" in found[0]


@pytest.mark.parametrize("right,wrong", [
    ("--tau 1.0", "--tou 1.0"),  # an unknown option
    ("--episodes 100", "--episodes x"),  # a value of the wrong type
])
def test_a_bad_inline_command_fails(right, wrong):
    text = TABLE.read_text()
    planted = text.replace(right, wrong, 1)
    assert planted != text
    assert len(problems(extract(planted, "docs/reproduction_table.md"))) == 1


def test_a_row_command_without_its_denoiser_fails(monkeypatch):
    text = TABLE.read_text()
    first = table_rows(text)[0]
    planted = text.replace(first["Command"],
                           first["Command"].replace(" --denoiser v1", ""), 1)
    assert planted != text
    found = row_problems(planted, monkeypatch)
    assert len(found) == 1 and "--denoiser" in found[0]


def test_a_row_command_with_other_options_fails_its_hash(monkeypatch):
    text = TABLE.read_text()
    first = table_rows(text)[0]
    planted = text.replace(first["Command"], first["Command"].replace("--K 64", "--K 63"), 1)
    found = row_problems(planted, monkeypatch)
    assert len(found) == 1 and "hashes to" in found[0]


def test_extraction_reads_every_shape():
    doc = "\n".join([
        "Run `difftetris eval --K 4",
        "--H 2` (wrapped), then:",
        "",
        "```bash",
        "$ difftetris show RUN_ID --episode N \\",
        "    --html replay.html   # a comment",
        "RAY_ADDRESS=auto difftetris eval --backend ray ... && difftetris report --all",
        "```",
        "",
        "    difftetris eval [--workers N] --db <a registry>",
        "",
        "| row | `difftetris eval --label 'a \\| b'` |",
    ])
    got = sorted((c.line, argv_of(c.text)) for c in extract(doc, "x.md"))
    assert got == [
        (1, ["eval", "--K", "4", "--H", "2"]),
        (5, ["show", "1", "--episode", "1", "--html", "replay.html"]),
        (7, ["eval", "--backend", "ray"]),
        (7, ["report", "--all"]),
        (10, ["eval", "--workers", "1", "--db", "1"]),
        (12, ["eval", "--label", "a | b"]),
    ]
    assert problems(extract(doc, "x.md")) == []
    assert problems(extract("`difftetris evaluate --K 4`", "x.md"))  # no such command


# ------------------------------------------------------------------ docs_table writes what
def _docs_table():
    spec = importlib.util.spec_from_file_location("docs_table",
                                                  ROOT / "benchmarks" / "docs_table.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_a_regenerated_table_passes_the_row_checks(tmp_path, capsys, monkeypatch):
    """What docs_table.py writes from a registry (the stored config hash beside each
    run's command) passes the same checks: the command replays the stored hash."""
    db = tmp_path / "runs.db"
    for label, extra in (("Mask + Heur", []), ("Mask + DQN (H=8)", ["--rerank", "dqn"])):
        code, _, err = run_cli(["eval", "--denoiser", "v1", "--K", "4", "--H", "2",
                                "--episodes", "1", "--max-steps", "2", "--label", label,
                                *extra, "--db", str(db)], capsys)
        assert code == 0, err
    out = tmp_path / "table.md"
    assert _docs_table().main(["--db", str(db), "--out", str(out)]) == 0
    text = out.read_text()
    assert len(table_rows(text)) == 2
    assert row_problems(text, monkeypatch) == []
    assert problems(extract(text, "table.md")) == []
