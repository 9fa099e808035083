"""DESIGN §11's score metrics (points per line, tetris share, at cap) in report (column and
json) and compare (per episode), against hand computations on a registry built row by row:
the decisions' ``lines`` are literal, so the expected figures are plain arithmetic."""

from __future__ import annotations

import json

import numpy as np
import pytest
from helpers import run_cli

from difftetris_cli.analysis import table as TB
from difftetris_cli.runs.registry import Registry

# episode: (score, termination, lines cleared by each decision)
EPISODES_A = [(2 + 60 + 60, "max_steps", [1, 4, 0, 4]),   # 9 lines, 2 tetrises
              (5 + 15, "game_over", [2, 0, 3]),          # 5 lines, 0 tetrises
              (0, "game_over", [0, 0])]                  # no line: both metrics 0
EPISODES_B = [(2, "game_over", [1, 0, 0, 0]),
              (60, "max_steps", [4, 0, 0]),
              (2 + 2, "max_steps", [1, 1])]


def _build(path, episodes_by_label):
    ids = {}
    with Registry(path) as reg:
        for label, episodes in episodes_by_label.items():
            run_id = reg.start_run("eval", {"planner": "expert", "seed": 0, "max_steps": 4,
                                            "episodes": len(episodes)}, label=label)
            ids[label] = run_id
            for ep, (score, term, lines) in enumerate(episodes):
                rows = [{"run_id": run_id, "episode": ep, "step": s, "piece": 0,
                         "next_piece": 0, "board": bytes(25), "action": 0, "chosen": 0,
                         "n_usable": 1, "masked_fraction": 0.0,
                         "rollout_scores": np.zeros(40, "<f4").tobytes(), "dqn_values": None,
                         "regret": 0.0, "latency_ms": 1.0, "lines": n,
                         "points": {0: 0, 1: 2, 2: 5, 3: 15, 4: 60}[n]}
                        for s, n in enumerate(lines)]
                reg.write_episode({"run_id": run_id, "episode": ep, "seed": 0, "score": score,
                                   "lines": sum(lines), "steps": len(lines),
                                   "termination": term}, rows)
            reg.set_status(run_id, "complete")
    return ids


def _by_hand(episodes):
    lines = sum(sum(ls) for _, _, ls in episodes)
    tetrises = sum(ls.count(4) for _, _, ls in episodes)
    score = sum(s for s, _, _ in episodes)
    at_cap = sum(t == "max_steps" for _, t, _ in episodes)
    return {"points_per_line": score / lines if lines else 0.0,
            "tetris_share": 4 * tetrises / lines if lines else 0.0,
            "pct_at_cap": 100.0 * at_cap / len(episodes)}


@pytest.fixture
def db(tmp_path):
    path = tmp_path / "runs.db"
    _build(path, {"alpha": EPISODES_A, "beta": EPISODES_B})
    return path


def test_report_json_has_the_score_metrics(db, capsys):
    code, out, err = run_cli(["report", "--db", str(db), "--format", "json", "--all"], capsys)
    assert code == 0, err
    rows = {r["label"]: r for r in json.loads(out)}
    for label, episodes in (("alpha", EPISODES_A), ("beta", EPISODES_B)):
        expected = _by_hand(episodes)
        for key, value in expected.items():
            assert rows[label][key] == pytest.approx(value), (label, key)
    assert rows["alpha"]["tetris_share"] == pytest.approx(8 / 14)


def test_report_markdown_shows_the_columns(db, capsys):
    code, out, _ = run_cli(["report", "--db", str(db), "--format", "markdown", "--all"], capsys)
    assert code == 0
    header = out.splitlines()[0]
    assert "Pts/line" in header and "Tetris%" in header and "At cap" in header
    alpha = next(line for line in out.splitlines() if line.startswith("| alpha"))
    assert "| 10.14 |" in alpha and "| 57% |" in alpha and "| 33% |" in alpha


def test_per_episode_metrics_for_compare(db):
    with Registry(db, create=False) as reg:
        run = next(r for r in TB.eval_runs(reg) if r["label"] == "alpha")
        eps = TB.episode_metrics_frame(reg, run["run_id"])
    assert eps["points_per_line"].tolist() == pytest.approx([122 / 9, 20 / 5, 0.0])
    assert eps["tetris_share"].tolist() == pytest.approx([8 / 9, 0.0, 0.0])


@pytest.mark.parametrize("metric,a,b", [
    ("tetris_share", [8 / 9, 0.0, 0.0], [0.0, 1.0, 0.0]),
    ("points_per_line", [122 / 9, 4.0, 0.0], [2.0, 15.0, 2.0]),
])
def test_compare_pairs_the_per_episode_metric(db, capsys, metric, a, b):
    code, out, err = run_cli(["compare", "--db", str(db), "--label", "alpha", "--label", "beta",
                              "--metric", metric, "--format", "json"], capsys)
    assert code == 0, err
    got = json.loads(out)
    assert got["metric"] == metric
    assert got["mean_a"] == pytest.approx(np.mean(a)) and got["mean_b"] == pytest.approx(np.mean(b))
