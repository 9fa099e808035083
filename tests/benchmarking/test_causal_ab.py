"""benchmarks/causal_ab.py times a snapshot of the package against this tree in one process:
the snapshot's planner must be the snapshot's own, lazy imports included (an architecture's
planner is imported when it is built), or every ``--base`` figure compares a tree with
itself."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]


def test_a_snapshot_plans_with_its_own_modules(tmp_path):
    snap = tmp_path / "snap"
    shutil.copytree(ROOT / "difftetris_cli", snap / "difftetris_cli",
                    ignore=shutil.ignore_patterns("__pycache__"))
    # a visible difference: the snapshot's causal planner keeps only its best candidate
    planner = snap / "difftetris_cli" / "planning" / "causal" / "planner.py"
    text = planner.read_text()
    rule = """        if mode in ("heuristic", "eltetris", "score", "value"):
            return int(np.argmax(rollout))"""
    assert rule in text
    planner.write_text(text.replace(rule, rule.replace(
        "np.argmax(rollout)", "np.argmin(np.where(np.isfinite(rollout), rollout, np.inf))")))
    out = subprocess.run(
        [sys.executable, str(ROOT / "benchmarks" / "causal_ab.py"), "--base", str(snap),
         "--denoiser", "v2", "--K", "8", "--H", "2", "--states", "6", "--reps", "1"],
        capture_output=True, text=True, cwd=ROOT, timeout=600)
    assert out.returncode == 0, out.stderr[-2000:]
    record = json.loads(out.stdout.strip().splitlines()[-1])
    assert record["sources"] == {"base": str(snap), "this": str(ROOT)}
    # the snapshot chose its worst candidate: its decisions are not this tree's
    assert record["this"]["same_decisions_as_first"] is False
