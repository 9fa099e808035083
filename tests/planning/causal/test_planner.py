"""The v2 planner end to end: named checkpoints, refusals, reranks, records, determinism."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch
from helpers import connect, records, run_cli, run_ids, tiny_denoiser

from difftetris_cli import weights
from difftetris_cli.evaluation.config import EvalConfig, build_planner, checkpoint_path
from difftetris_cli.game import engine as T
from difftetris_cli.planning.base import PlanState
from difftetris_cli.planning.causal.model import (
    PlanModelV2,
    PlanModelV2Config,
    load_plan_model_v2,
    save_plan_model_v2,
)
from difftetris_cli.planning.causal.planner import PlannerV2
from difftetris_cli.planning.checkpoints import CheckpointError
from difftetris_cli.planning.maskgit.model import load_denoiser


def tiny_v2(path: Path, seed: int = 0, horizon: int = 4) -> Path:
    torch.manual_seed(seed)
    model = PlanModelV2(PlanModelV2Config(horizon=horizon, d_model=32, n_layers=1, n_heads=2,
                                          d_ff=32))
    save_plan_model_v2(model, path, {"tiny": True}, "1" * 64)
    return path


@pytest.fixture(scope="module")
def v2_path(tmp_path_factory) -> Path:
    return tiny_v2(tmp_path_factory.mktemp("v2") / "v2.safetensors")


def _eval(v2_path, db, *extra):
    return ["eval", "--denoiser", v2_path, "--K", "8", "--H", "4", "--episodes", "3",
            "--max-steps", "25", "--seed", "4", "--db", db, *extra]


def test_named_checkpoints_resolve_to_the_shipped_files(tmp_path):
    assert checkpoint_path("v1", "denoiser") == str(weights.DENOISERS["v1"])
    assert checkpoint_path("v2", "denoiser") == str(weights.DENOISERS["v2"])
    assert checkpoint_path(None, "denoiser") == str(weights.DENOISERS[weights.DEFAULT_DENOISER])
    assert checkpoint_path("dqn", "dqn") == str(weights.CRITICS["dqn"])
    other = tmp_path / "mine.safetensors"
    assert checkpoint_path(str(other), "denoiser") == str(other)


def test_v1_and_v2_files_refuse_each_other(tmp_path, v2_path):
    v1 = tiny_denoiser(tmp_path / "v1.safetensors")
    with pytest.raises(CheckpointError, match="difftetris-denoiser-v2"):
        load_denoiser(v2_path)
    with pytest.raises(CheckpointError, match="difftetris-denoiser-v1"):
        load_plan_model_v2(v1)
    assert isinstance(load_plan_model_v2(v2_path), PlanModelV2)


def test_train_denoiser_v2_refuses_a_dataset_without_plan_pieces(tmp_path, capsys):
    data = tmp_path / "t.npz"
    assert run_cli(["gen-data", "--episodes", "2", "--max-steps", "20", "--horizon", "4",
                    "--top-pct", "100", "--out", data, "--db", tmp_path / "d.db"], capsys)[0] == 0
    with np.load(data) as z:  # the same windows in the v1 dataset format: no plan pieces
        arrays = {k: z[k] for k in z.files if k not in ("plan_pieces", "meta")}
        meta = json.loads(str(z["meta"])) | {"format": "difftetris-dataset-v1"}
    old = tmp_path / "old.npz"
    np.savez_compressed(old, meta=np.array(json.dumps(meta)), **arrays)
    db = tmp_path / "t.db"
    code, out, err = run_cli(["train-denoiser", "--arch", "v2", "--data", old, "--out",
                              tmp_path / "o.safetensors", "--epochs", "1", "--db", db], capsys)
    assert code == 2 and "plan pieces" in err and len(err.strip().splitlines()) == 1
    assert not db.exists() or not run_ids(db)
    # and a v2 dataset trains (one epoch), giving a checkpoint eval can name by path
    code, out, err = run_cli(["train-denoiser", "--arch", "v2", "--data", data, "--out",
                              tmp_path / "o.safetensors", "--epochs", "1", "--threads", "1",
                              "--db", db], capsys)
    assert code == 0, err
    summary = json.loads(out)
    assert 0.0 <= summary["final"]["val_first_top5"] <= 1.0
    assert isinstance(load_plan_model_v2(tmp_path / "o.safetensors"), PlanModelV2)


def test_v1_refuses_the_v2_only_reranks(tmp_path, capsys):
    v1 = tiny_denoiser(tmp_path / "v1.safetensors")
    for rerank in ("eltetris", "mpc"):
        code, _, err = run_cli(["eval", "--denoiser", v1, "--rerank", rerank, "--db",
                                tmp_path / "r.db"], capsys)
        assert code == 2 and "not supported" in err and f"--rerank {rerank}" in err
    assert not (tmp_path / "r.db").exists()


@pytest.mark.parametrize("rerank", ["heuristic", "eltetris", "dqn", "hybrid", "mpc"])
def test_every_rerank_records_consistent_decisions(tmp_path, capsys, v2_path, rerank):
    db = tmp_path / "r.db"
    code, _, err = run_cli(_eval(v2_path, db, "--rerank", rerank), capsys)
    assert code == 0, err
    con = connect(db)
    cfg = json.loads(con.execute("SELECT config FROM runs").fetchone()[0])
    rows = con.execute("SELECT board, piece, action, chosen, rollout_scores, dqn_values, "
                       "regret, n_usable FROM decisions").fetchall()
    terms = [t for (t,) in con.execute("SELECT termination FROM episodes")]
    con.close()
    assert cfg["denoiser"] == str(v2_path) and len(cfg["denoiser_sha256"]) == 64
    assert "infeasible_action" not in terms
    for board, piece, action, chosen, rs, dv, regret, n_usable in rows:
        scores = np.frombuffer(rs, "<f4").astype(np.float64)
        assert len(scores) == 8 and np.isfinite(scores[chosen]) and n_usable >= 1
        assert regret == pytest.approx(scores[np.isfinite(scores)].max() - scores[chosen],
                                       abs=1e-4)
        rows_ = T.pack_rows(T.unpack_board_bytes(board)[None])
        assert T.valid_mask_rows(rows_, np.array([piece]))[0, action]  # masked: legal
        assert (dv is None) == (rerank in ("heuristic", "eltetris"))
        if rerank == "dqn":  # a candidate dead under every future carries NO_MOVE_VALUE
            values = np.frombuffer(dv, "<f4").astype(np.float64)
            alive = np.isfinite(values) & (values > -1e30)
            if alive.any():
                assert values[chosen] == values[alive].max()
        if rerank in ("heuristic", "eltetris"):
            assert regret == 0.0


def test_v2_records_are_identical_across_workers(tmp_path, capsys, v2_path):
    one, two = tmp_path / "one.db", tmp_path / "two.db"
    assert run_cli(_eval(v2_path, one), capsys)[0] == 0
    assert run_cli(_eval(v2_path, two, "--workers", "2"), capsys)[0] == 0
    assert records(one, run_ids(one)[0]) == records(two, run_ids(two)[0])


def test_oracle_pieces_use_one_future_the_true_one(v2_path):
    cfg = EvalConfig(denoiser=str(v2_path), K=8, H=4, oracle_pieces=True, futures=3)
    planner = build_planner(cfg)
    assert isinstance(planner, PlannerV2) and planner.M == 1
    game = T.TetrisGame(0, 0, 10)
    state = PlanState(game.rows.copy(), game.piece, game.next_piece, game.rng)
    planner.start_episode(0, 0)
    futures = planner._futures(state)
    assert futures.shape == (1, 4)
    np.testing.assert_array_equal(futures[0], state.true_future(4))


def test_constraint_none_makes_infeasible_plans_unusable(tmp_path, capsys, v2_path):
    db = tmp_path / "n.db"
    code, _, err = run_cli(_eval(v2_path, db, "--constraint", "none"), capsys)
    assert code == 0, err
    con = connect(db)
    masks = [m for (m,) in con.execute("SELECT masked_fraction FROM decisions")]
    rows = con.execute("SELECT rollout_scores, n_usable FROM decisions").fetchall()
    con.close()
    assert all(m == 0.0 for m in masks)
    for rs, n_usable in rows:
        assert np.isfinite(np.frombuffer(rs, "<f4")).sum() == n_usable


def test_sampler_eltetris_terms_match_a_replay_of_every_plan(v2_path):
    """The El-Tetris placement terms the sampler sums equal a separate replay's."""
    from difftetris_cli.planning.causal.sampler import sample_plans_v2
    from difftetris_cli.planning.scoring import replay

    model = load_plan_model_v2(v2_path)
    from difftetris_cli.game.expert import expert_scores

    game = T.TetrisGame(3, 0, 40)
    for _ in range(15):  # a mid-game board
        game.step(expert_scores(game.rows, game.piece, game.next_piece).action)
    futures = np.random.default_rng(1).integers(7, size=(3, 4))
    plans = sample_plans_v2(model, game.rows, game.piece, game.next_piece, 12, 4, 1.0,
                            np.random.default_rng(2), futures, eltetris=True)
    K, M = plans.leaf_terms.shape
    seq = np.concatenate([np.full((M, 1), game.piece), np.full((M, 1), game.next_piece),
                          futures], axis=1)
    pieces = np.repeat(seq[None, :, :5], K, axis=0).reshape(K * M, -1)
    r = replay(game.rows, plans.future_actions.reshape(K * M, 4), pieces)
    ok = plans.leaf_usable.reshape(-1) & np.repeat(plans.exists, M)
    np.testing.assert_allclose(plans.leaf_terms.reshape(-1)[ok], r.terms[ok])
    np.testing.assert_array_equal(plans.leaf_rows.reshape(K * M, -1)[ok], r.rows[ok])
    np.testing.assert_array_equal(plans.leaf_lines.reshape(-1)[ok], r.lines[ok])
    assert ok.sum() > 10


@pytest.mark.parametrize("rerank", ["heuristic", "eltetris"])
def test_survival_tail_scores_the_prefix_and_penalises_tail_deaths(v2_path, rerank):
    """``--tail survival``: prefix leaf score minus the death penalty x the share of futures
    whose tail dies; ``--tail leaf``: the mean score of the tails' final boards."""
    from difftetris_cli.game.expert import eltetris_board_terms
    from difftetris_cli.planning.causal.sampler import sample_plans_v2

    model = load_plan_model_v2(v2_path)
    board = np.zeros((20, 10), bool)
    board[9:] = True
    board[9:, 4] = False  # a deep well: tails die often on this stack
    board[12:, 2] = False
    rows = T.pack_rows(board[None]).astype(np.int32)
    state = PlanState(rows, 0, 6)
    futures = np.random.default_rng(3).integers(7, size=(4, 4))
    planner = PlannerV2(model, K=16, H=4, rerank=rerank, futures=4)
    plans = sample_plans_v2(model, rows, 0, 6, 16, 4, 1.0, np.random.default_rng(5), futures,
                            eltetris=rerank == "eltetris")
    rollout, _ = planner._score(state, plans, futures)
    if rerank == "eltetris":
        base = (plans.prefix_terms + eltetris_board_terms(plans.prefix_rows)
                - 100.0 * plans.prefix_dead)
    else:
        base = T.heuristic_score_rows(plans.prefix_rows, plans.prefix_lines, plans.prefix_dead,
                                      100.0)
    deaths = (plans.leaf_dead & ~plans.prefix_dead[:, None]).mean(axis=1)
    ok = plans.usable
    np.testing.assert_allclose(rollout[ok], (base - 100.0 * deaths)[ok])
    assert np.all(np.isneginf(rollout[~ok]))
    assert deaths[ok].max() > 0  # the board makes some tails die
    leaf = PlannerV2(model, K=16, H=4, rerank=rerank, futures=4, tail="leaf")
    lr, _ = leaf._score(state, plans, futures)
    assert not np.allclose(lr[ok], rollout[ok])
