"""Tests that each fail on one single-line bug the rest of the suite would let through:
the hybrid z-score pool, the episode transaction, regret against the chosen candidate,
and the masked fraction over live rows only."""

from __future__ import annotations

import sqlite3

import numpy as np
import pytest

from difftetris_cli.evaluation.config import EvalConfig
from difftetris_cli.evaluation.episode import play_episode
from difftetris_cli.game import engine as T
from difftetris_cli.planning.base import PlanState
from difftetris_cli.planning.critic import NO_MOVE_VALUE
from difftetris_cli.planning.maskgit.inference import DenoiserRunner
from difftetris_cli.planning.maskgit.planner import (
    Candidates,
    DiffusionPlanner,
    rerank,
    rollout_scores,
    sample_masked,
    zscore,
)
from difftetris_cli.runs.registry import Registry


@pytest.fixture(scope="module")
def model(tiny_maskgit):
    return tiny_maskgit


# ---------------------------------------------------------------------------- hybrid pool
def test_hybrid_zscores_the_alive_candidates_only():
    """A dead candidate carries the critic's real no-move value; it must not enter the pool."""
    k = 4
    c = Candidates(np.zeros((k, 2), np.int64), np.zeros((k, 20), np.int32),
                   np.zeros(k, np.int64), np.array([True, False, False, False]),
                   np.ones(k, bool), np.zeros(4, np.int64), 0.0)
    rollout = np.array([-100.0, 0.0, 0.05, 0.0])
    dqn = np.array([NO_MOVE_VALUE, 0.0, -1.0, 1.0])
    assert rerank(rollout, dqn, c, "hybrid", 1.0) == 3  # z over [0, -1, 1] only
    alive = np.array([False, True, True, True])
    z = zscore(dqn, alive)
    assert z[0] == 0.0
    np.testing.assert_allclose(z[1:], (dqn[1:] - dqn[1:].mean()) / dqn[1:].std())
    # entries outside the pool do not move the figures of those inside it
    other = dqn.copy()
    other[0] = 12345.0
    np.testing.assert_array_equal(zscore(other, alive), z)


# ---------------------------------------------------------------------------- one transaction
def test_a_failing_episode_row_commits_none_of_its_decisions(tmp_path):
    db = tmp_path / "r.db"
    reg = Registry(db)
    run_id = reg.start_run("eval", {"seed": 0})
    board = T.pack_board_bytes(np.zeros((20, 10), bool))
    decisions = [{"run_id": run_id, "episode": 0, "step": s, "piece": 0, "next_piece": 1,
                  "board": board, "action": 0, "chosen": 0, "n_usable": 1,
                  "masked_fraction": 0.0, "rollout_scores": b"\0\0\0\0", "dqn_values": None,
                  "regret": 0.0, "latency_ms": 1.0, "lines": 0, "points": 0}
                 for s in range(3)]
    row = {"run_id": run_id, "episode": 0, "seed": 0, "score": 0, "lines": 0, "steps": 3,
           "termination": "game_over"}
    con = sqlite3.connect(db)
    with con:  # an episodes row already there: the episode's insert will fail
        con.execute("INSERT INTO episodes VALUES (?, 0, 0, 0, 0, 0, 'game_over')", [run_id])
    con.close()
    with pytest.raises(sqlite3.IntegrityError):
        reg.write_episode(row, decisions)
    reg.close()
    con = sqlite3.connect(db)
    n = con.execute("SELECT COUNT(*) FROM decisions WHERE run_id = ?", [run_id]).fetchone()[0]
    con.close()
    assert n == 0


# ---------------------------------------------------------------------------- regret
class ContraryCritic:
    """Values the opposite of the section-2 score: the critic disagrees with the rollout."""

    def values(self, rows, pieces, next_pieces):
        score = T.heuristic_score_rows(rows, np.zeros(len(rows), np.int64),
                                       np.zeros(len(rows), bool), 100.0)
        return (-score).astype(np.float32)


@pytest.mark.parametrize("mode", ["dqn", "hybrid"])
def test_regret_is_measured_against_the_chosen_candidate(model, mode):
    planner = DiffusionPlanner(model, K=16, H=3, rerank=mode, alpha=50.0,
                               critic=ContraryCritic())
    cfg = EvalConfig(K=16, H=3, rerank=mode, seed=5, max_steps=12)
    row, decisions = play_episode(planner, cfg, 0)
    positive = 0
    for d in decisions:
        scores = np.frombuffer(d["rollout_scores"], dtype="<f4").astype(np.float64)
        usable = np.isfinite(scores)
        expected = float(scores[usable].max() - scores[d["chosen"]])
        assert d["regret"] == pytest.approx(expected, abs=1e-4)
        positive += expected > 0
    assert positive > 0  # the stub critic really overrules the rollout
    planner.start_episode(5, 1)
    state = PlanState(np.zeros((1, 20), np.int32), 2, 5)
    dec = planner.plan(state)
    s = dec.rollout_scores.astype(np.float64)
    assert dec.regret == pytest.approx(float(s[np.isfinite(s)].max() - s[dec.chosen]), abs=1e-4)


# ---------------------------------------------------------------------------- masked fraction
def _near_full_board() -> np.ndarray:
    """Rows 4..19 full but for one hole each (no line can clear), rows 0..3 empty."""
    board = np.zeros((20, 10), bool)
    board[4:] = True
    for y in range(4, 20):
        board[y, (3 * y) % 10] = False
    return T.pack_rows(board[None]).astype(np.int32)


def test_masked_fraction_counts_live_rows_only(model):
    rows = _near_full_board()
    state = PlanState(rows, 0, 3)
    runner = DenoiserRunner(model)
    K, H = 24, 4
    pieces = np.array([0, 3, 6, 1, 2, 4], dtype=np.int64)
    c = sample_masked(runner, state, K, H, 1.0, np.random.default_rng(0), pieces)
    # replay every candidate: the live rows of each step and their feasibility masks
    masked, total, died_early = 0, 0, 0
    for k in range(K):
        r = rows.copy()
        for h in range(H):
            feas = T.valid_mask_rows(r, pieces[h:h + 1])[0]
            if not feas.any():
                break
            masked += int((~feas).sum())
            total += feas.size
            r, _, over = T.place_rows(r, pieces[h:h + 1], c.actions[k, h:h + 1])
            if over[0] or not T.valid_mask_rows(r, pieces[h + 1:h + 2])[0].any():
                died_early += h < H - 1
                break
    assert died_early > 0  # candidates die before H: dead rows exist at later steps
    assert c.masked_fraction == pytest.approx(masked / total, rel=1e-12)
    assert np.all(np.isfinite(rollout_scores(c, 100.0)))
