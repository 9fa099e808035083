"""Bit-identity check of the causal planners' decisions across a speed change.

``record OUT.json`` plays short evals of the shipped causal configurations (and the
bench's decision digests, v1's included) and writes what each decision recorded: the
action, the chosen slot and the bytes of ``rollout_scores`` and ``dqn_values`` (as
sha256). ``compare OUT.json`` plays them again and says which differ. A change that only
makes a decision faster must leave every one of them equal.

    .venv/bin/python benchmarks/decision_check.py record /tmp/decisions_before.json
    .venv/bin/python benchmarks/decision_check.py compare /tmp/decisions_before.json

``--src DIR`` (first): run the package found in DIR (a snapshot, e.g. ``git archive`` of
a commit) instead of the installed one, so that edits others make to a shared working
tree while the check runs cannot enter it. Extra arguments after the file are passed to
every eval and bench (e.g. ``--precision bf16`` to pin bf16's own records).
"""

from __future__ import annotations

import hashlib
import json
import sqlite3
import subprocess
import sys
import tempfile
from pathlib import Path

DT = [str(Path(sys.executable).with_name("difftetris"))]
SHORT = ["--episodes", "2", "--max-steps", "60", "--seed", "0", "--threads", "1"]
EVALS = {
    "v2 K64 H4 heuristic": ["--denoiser", "v2", "--K", "64", "--H", "4", "--rerank", "heuristic"],
    "v2 K64 H8 heuristic": ["--denoiser", "v2", "--K", "64", "--H", "8", "--rerank", "heuristic"],
    "v2 K64 H4 eltetris M2": ["--denoiser", "v2", "--K", "64", "--H", "4", "--rerank",
                              "eltetris", "--futures", "2"],
    "tetris K64 H2 score expectimax": ["--denoiser", "tetris", "--K", "64", "--H", "2",
                                       "--rerank", "score", "--tail", "expectimax"],
    "tetris K64 H8 score survival": ["--denoiser", "tetris", "--K", "64", "--H", "8",
                                     "--rerank", "score"],
    "tetris K64 H2 mpc points": ["--denoiser", "tetris", "--K", "64", "--H", "2", "--rerank",
                                 "mpc", "--dqn", "points", "--gamma", "0.97"],
    "v2 K64 H8 mpc leaf": ["--denoiser", "v2", "--K", "64", "--H", "8", "--rerank", "mpc",
                           "--tail", "leaf"],
    "teacher tetris": ["--planner", "expert", "--expert-eval", "tetris"],
    "tetris K64 H8 score teacher M2": ["--denoiser", "tetris", "--K", "64", "--H", "8",
                                       "--futures", "2", "--rerank", "score", "--tail",
                                       "teacher"],
    "tetris K64 H4 value": ["--denoiser", "tetris", "--K", "64", "--H", "4", "--rerank",
                            "value"],
    "tetris K64 H4 search surface": ["--denoiser", "tetris", "--K", "64", "--H", "4",
                                     "--rerank", "score", "--tail", "search",
                                     "--tetris-weights", "surface"],
    "teacher tetris surface-tall": ["--planner", "expert", "--expert-eval", "tetris",
                                    "--tetris-weights", "surface-tall"],
}
BENCHES = {
    "bench v1 K16 H4": ["--denoiser", "v1", "--K", "16", "--H", "4"],
    "bench v2 K64 H8": ["--denoiser", "v2", "--K", "64", "--H", "8"],
    "bench tetris K64 H2 expectimax": ["--denoiser", "tetris", "--K", "64", "--H", "2",
                                       "--rerank", "score", "--tail", "expectimax"],
}
V1_ONLY = ("--precision", "--compile")


def _sha(blob: bytes | None) -> str | None:
    return None if blob is None else hashlib.sha256(blob).hexdigest()[:16]


def run_eval(args: list[str], db: Path) -> list[list]:
    subprocess.run([*DT, "eval", *args, *SHORT, "--db", str(db), "--format", "json"],
                   check=True, stdout=subprocess.DEVNULL)
    con = sqlite3.connect(db)
    rows = con.execute("SELECT episode, step, action, chosen, rollout_scores, dqn_values "
                       "FROM decisions ORDER BY episode, step").fetchall()
    con.close()
    return [[e, s, a, c, _sha(r), _sha(d)] for e, s, a, c, r, d in rows]


def run_bench(args: list[str]) -> str:
    out = subprocess.run([*DT, "bench", *args, "--decisions", "12", "--no-sequential",
                          "--json"], check=True, capture_output=True,
                         text=True).stdout
    return json.loads(out.strip().splitlines()[-1])["decisions_digest"]


def collect(extra: list[str]) -> dict[str, object]:
    out: dict[str, object] = {}
    with tempfile.TemporaryDirectory() as tmp:
        for i, (name, args) in enumerate(EVALS.items()):
            out[name] = run_eval(args + extra, Path(tmp) / f"{i}.db")
            print(f"{name}: {len(out[name])} decisions", file=sys.stderr, flush=True)
    for name, args in BENCHES.items():
        if "v1" in args and any(a in extra for a in V1_ONLY):
            continue
        out[name] = run_bench(args + extra)
        print(f"{name}: {out[name]}", file=sys.stderr, flush=True)
    return out


def use_source(src: str) -> None:
    """Run ``difftetris`` from the package in ``src`` (checked at import)."""
    src = str(Path(src).resolve())
    code = (f"import sys; sys.path.insert(0, {src!r}); import difftetris_cli; "
            f"assert difftetris_cli.__file__.startswith({src!r}), difftetris_cli.__file__; "
            "from difftetris_cli.cli import main; sys.argv = ['difftetris'] + sys.argv[1:]; "
            "main()")
    DT[:] = [sys.executable, "-c", code]


USAGE = "usage: decision_check.py [--src DIR] record|compare FILE.json [eval options...]"


def main(argv: list[str]) -> int:
    if argv[:1] == ["--src"] and len(argv) >= 2:
        use_source(argv[1])
        argv = argv[2:]
    if len(argv) < 2 or argv[0] not in ("record", "compare"):
        print(USAGE, file=sys.stderr)
        return 2
    mode, path, extra = argv[0], Path(argv[1]), argv[2:]
    now = collect(extra)
    if mode == "record":
        path.write_text(json.dumps(now))
        return 0
    before = json.loads(path.read_text())
    bad = [k for k in before if before[k] != now.get(k)]
    for k in bad:
        a, b = before[k], now.get(k)
        if isinstance(a, list) and isinstance(b, list):
            first = next((i for i, (x, y) in enumerate(zip(a, b, strict=False)) if x != y),
                         min(len(a), len(b)))
            print(f"DIFFERS {k}: first at decision {first} of {len(a)}/{len(b)}")
        else:
            print(f"DIFFERS {k}: {a} -> {b}")
    print("identical" if not bad else f"{len(bad)} of {len(before)} differ")
    return 1 if bad else 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
