"""Episodes per second of ``difftetris eval`` with ``--backend local`` and ``--backend ray``.

    python benchmarks/ray_vs_local.py --episodes 8 24 --workers 2 [--address auto]

Each run is the real command in a fresh process (shipped checkpoints, ``--K 16 --H 4
--max-steps 200`` unless ``--flags`` says otherwise), the backends alternating, one
registry per run in a temporary folder. For every run it prints the command's wall
time (Ray: including starting a local Ray instance, its actors and their planners) and
episodes per second, and it checks that the backends recorded the same rows. With two
episode counts it also splits Ray's extra time into a fixed part (start-up) and a part
per episode (the slope of wall time against episodes; see docs/cluster.md). With
``--address`` the Ray runs join that cluster instead of starting one.
"""

from __future__ import annotations

import argparse
import json
import shlex
import sqlite3
import subprocess
import sys
import tempfile
import time
from pathlib import Path

HERE = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(HERE / "tests"))

from helpers import records  # noqa: E402  (tests/helpers.py: the compared columns)


def run_once(backend: str, episodes: int, workers: int, flags: list[str], db: Path,
             address: str | None = None) -> dict:
    """One ``difftetris eval`` in a fresh process: wall time, decisions, records."""
    argv = [sys.executable, "-m", "difftetris_cli", "eval", "--episodes", str(episodes),
            "--workers", str(workers), "--backend", backend, "--db", str(db), *flags]
    if backend == "ray" and address:
        argv += ["--address", address]
    start = time.perf_counter()
    proc = subprocess.run(argv, capture_output=True, text=True, cwd=HERE)
    wall = time.perf_counter() - start
    if proc.returncode != 0:
        raise SystemExit(f"{shlex.join(argv)} failed:\n{proc.stderr}")
    run_id = json.loads(proc.stdout)["run_id"]
    conn = sqlite3.connect(db)
    decisions, ms = conn.execute("SELECT COUNT(*), AVG(latency_ms) FROM decisions").fetchone()
    conn.close()
    return {"wall_s": wall, "decisions": decisions, "ms": ms, "records": records(db, run_id),
            "command": shlex.join(["difftetris", *argv[3:]])}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--episodes", type=int, nargs="+", default=[8])
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--flags", default="--K 16 --H 4 --max-steps 200")
    ap.add_argument("--address", default=None, help="a running Ray cluster (default: start one)")
    args = ap.parse_args()
    flags = shlex.split(args.flags)
    wall: dict[tuple[str, int], float] = {}
    with tempfile.TemporaryDirectory() as tmp:
        for n in args.episodes:
            got = {}
            for backend in ("local", "ray"):
                r = run_once(backend, n, args.workers, flags, Path(tmp) / f"{backend}{n}.db",
                             args.address)
                got[backend], wall[backend, n] = r, r["wall_s"]
                print(f"{n:3d} episodes  {backend:5s}  {r['wall_s']:6.2f} s  "
                      f"{n / r['wall_s']:5.2f} episodes/s  {r['decisions']} decisions  "
                      f"{r['ms']:.1f} ms/decision  ({r['command']})", flush=True)
            same = got["local"]["records"] == got["ray"]["records"]
            extra = wall["ray", n] - wall["local", n]
            print(f"{n:3d} episodes  records identical: {same}; ray takes {extra:+.2f} s "
                  f"more = {extra / n:+.3f} s per episode", flush=True)
    if len(args.episodes) >= 2:
        lo, hi = min(args.episodes), max(args.episodes)
        for backend in ("local", "ray"):
            slope = (wall[backend, hi] - wall[backend, lo]) / (hi - lo)
            fixed = wall[backend, lo] - slope * lo
            print(f"{backend:5s}: {fixed:5.2f} s fixed + {slope:.3f} s per episode")
        d_slope = ((wall["ray", hi] - wall["ray", lo]) - (wall["local", hi] - wall["local", lo]))
        print(f"ray's marginal overhead: {d_slope / (hi - lo):+.3f} s per episode")


if __name__ == "__main__":
    main()
