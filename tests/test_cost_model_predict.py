"""benchmarks/cost_model.py --predict-makefile: the Makefile's rows are read as make would
expand them, and a row's hours are episodes x decisions per episode x ms / workers, checked
against a hand computation on a tiny Makefile and a tiny registry (nothing timed, no real
registry)."""

from __future__ import annotations

import importlib.util
import json
import sqlite3
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]

spec = importlib.util.spec_from_file_location("cost_model", ROOT / "benchmarks" / "cost_model.py")
cm = importlib.util.module_from_spec(spec)
spec.loader.exec_module(cm)

COEF = {"fixed ms": 2.0, "ms per position": 1.0, "ms per tail candidate-step": 0.5,
        "ms per candidate": 0.25}

MAKEFILE = """\
DT      := .venv/bin/difftetris
WORKERS ?= 1
WORKERS ?= 7
MAX_STEPS ?= 100
EPISODES ?= 3
ROW = $(DT) eval --episodes $(EPISODES) --workers $(WORKERS) \\
\t--max-steps $(MAX_STEPS) $(if $(NOPE),--address x) --seed 0
ROWS := row-a row-b \\
\trow-c

row-a: install
\t$(ROW) --denoiser tetris --K 8 --H 4 --futures 2 --rerank score \\
\t\t--label "A (H=4, M=2)"
row-b: install
\t$(ROW) --denoiser v2 --K 16 --H 2
row-c: install
\t$(ROW) --planner expert --expert-eval tetris --label "Teacher"
table: $(ROWS)
\techo done
"""


def test_makefile_rows_expand_like_make():
    rows = cm.makefile_rows(MAKEFILE, "table", {"EPISODES": "4"})
    assert [r["row"] for r in rows] == ["row-a", "row-b", "row-c"]
    a = rows[0]["config"]
    assert (a["K"], a["H"], a["futures"], a["rerank"], a["denoiser"]) == (8, 4, 2, "score",
                                                                         "tetris")
    assert (a["episodes"], a["workers"], a["max_steps"]) == (4, 1, 100)  # ?= keeps the first
    assert a["label"] == "A (H=4, M=2)" and a["tail"] == "survival"
    assert "address" not in a  # $(if) of an empty variable is empty
    assert rows[2]["config"]["planner"] == "expert"


def test_each_row_takes_the_fit_of_its_rerank_and_tail():
    score = {"fixed ms": 10.0, "ms per position": 0.0, "ms per tail candidate-step": 0.0,
             "ms per candidate": 0.0}
    fits = [{"coef": COEF, "name": "v2"},
            {"coef": score, "rerank": "score", "tail": "survival", "name": "score"}]
    text = MAKEFILE.replace("--K 8", "--K 16")  # inside the grids' K
    a, b, c = cm.predict(text, fits, [], "table", {"EPISODES": "5"})["rows"]
    assert (a["fit"], a["coverage"], a["predicted_ms"]) == ("score", "fit", 10.0)
    assert (b["fit"], b["coverage"]) == ("v2", "fit")  # heuristic, survival: v2's grid
    assert c["coverage"] == "not covered"
    # no fit of a row's rerank and tail: the first fit's sampler cost, marked
    only_score = cm.predict(text, fits[1:], [], "table", {})["rows"][1]
    assert (only_score["coverage"], only_score["predicted_ms"]) == ("sampler only", 10.0)


def test_predicted_ms_and_hours_by_hand():
    # row-a: 2 + 1 * 4 + 0.5 * (8 * 2 * (4 - 2)) + 0.25 * 8 = 24 ms; 5 episodes at the
    # 100 cap on 2 workers: 5 * 100 * 24 / 2 ms = 6000 ms
    result = cm.predict(MAKEFILE, COEF, [], "table", {"EPISODES": "5", "WORKERS": "2"})
    a, b, c = result["rows"]
    assert a["predicted_ms"] == pytest.approx(24.0)
    assert a["predicted_h"] == pytest.approx(6000 / 3.6e6)
    assert a["coverage"] == "sampler only"  # the score rerank was not timed
    assert b["coverage"] == "fit" and b["predicted_ms"] == pytest.approx(2 + 2 + 0 + 4)
    assert c["coverage"] == "not covered" and c["predicted_h"] is None
    assert result["totals"]["not_covered"] == ["row-c"]
    # the episodes and the workers both count
    one = cm.predict(MAKEFILE, COEF, [], "table", {"EPISODES": "5", "WORKERS": "1"})
    assert one["rows"][0]["predicted_h"] == pytest.approx(2 * a["predicted_h"])
    ten = cm.predict(MAKEFILE, COEF, [], "table", {"EPISODES": "10", "WORKERS": "2"})
    assert ten["rows"][0]["predicted_h"] == pytest.approx(2 * a["predicted_h"])
    # no more workers busy than there are episodes
    assert cm.row_hours(24.0, 2, 100, 8) == pytest.approx(2 * 100 * 24 / 2 / 3.6e6)


def _registry(path, runs):
    con = sqlite3.connect(path)
    con.executescript("""
        CREATE TABLE runs (run_id TEXT, command TEXT, label TEXT, config TEXT, status TEXT,
                           started_at TEXT, finished_at TEXT);
        CREATE TABLE episodes (run_id TEXT, episode INTEGER, steps INTEGER);
        CREATE TABLE decisions (run_id TEXT, episode INTEGER, step INTEGER, latency_ms REAL);
    """)
    for run_id, config, steps, ms, (t0, t1) in runs:
        con.execute("INSERT INTO runs VALUES (?, 'eval', ?, ?, 'complete', ?, ?)",
                    (run_id, run_id, json.dumps(config), t0, t1))
        for e, n in enumerate(steps):
            con.execute("INSERT INTO episodes VALUES (?, ?, ?)", (run_id, e, n))
            con.executemany("INSERT INTO decisions VALUES (?, ?, ?, ?)",
                            [(run_id, e, s, ms) for s in range(n)])
    con.commit()
    con.close()


def test_registry_run_matched_and_compared(tmp_path):
    db = str(tmp_path / "r.db")
    a = {"denoiser": "tetris", "K": 8, "H": 4, "futures": 2, "rerank": "score", "seed": 0,
         "max_steps": 100, "workers": 2, "episodes": 2}
    other = a | {"K": 16}  # another configuration: not matched
    _registry(db, [("run-a", a, [30, 50], 48.0, ("2026-01-01T00:00:00Z", "2026-01-01T00:00:09Z")),
                   ("run-o", other, [100], 1.0, ("2026-01-01T00:00:00Z", "2026-01-01T00:01:00Z"))])
    runs = cm.registry_runs(db)
    result = cm.predict(MAKEFILE, COEF, runs, "table", {"EPISODES": "5", "WORKERS": "2"},
                        check_runs=runs)
    row = result["rows"][0]
    assert row["steps_per_episode"] == pytest.approx(40.0)  # the matched run's mean
    assert row["predicted_h"] == pytest.approx(5 * 40 * 24 / 2 / 3.6e6)
    assert row["predicted_h_at_cap"] == pytest.approx(5 * 100 * 24 / 2 / 3.6e6)
    assert result["rows"][1]["steps_from"].startswith("the cap")
    (m,) = row["measured"]
    assert m["run_id"] == "run-a" and m["decisions"] == 80
    assert m["mean_ms"] == pytest.approx(48.0) and m["ms_ratio"] == pytest.approx(2.0)
    assert m["latency_sum_h"] == pytest.approx(80 * 48 / 3.6e6)
    assert m["predicted_wall_h"] == pytest.approx(80 * 24 / 2 / 3.6e6)  # its 2 workers
    assert m["wall_h"] == pytest.approx(9 / 3600)
    assert m["wall_ratio"] == pytest.approx(9 / (80 * 24 / 2 / 1000))
    assert [c["run_id"] for c in result["check"]] == ["run-a", "run-o"]
