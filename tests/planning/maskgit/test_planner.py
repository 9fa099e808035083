"""PlanDenoiser, both samplers, reranking and checkpoints (DESIGN §4-6)."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from difftetris_cli.errors import UserError
from difftetris_cli.game import engine as T
from difftetris_cli.planning.base import PlanState, decision_regret
from difftetris_cli.planning.maskgit.model import (
    DenoiserConfig,
    PlanDenoiser,
    load_denoiser,
    random_mask,
    save_denoiser,
)
from difftetris_cli.planning.maskgit.planner import (
    Candidates,
    DenoiserRunner,
    DiffusionPlanner,
    maskgit_schedule,
    rerank,
    sample_categorical,
    sample_masked,
    sample_maskgit,
    simulate,
    zscore,
)


@pytest.fixture(scope="module")
def model(maskgit_model):
    return maskgit_model


def random_states(n: int, seed: int) -> list[PlanState]:
    """Mid-game boards from random feasible play (stacks with holes and overhangs)."""
    rng = np.random.default_rng(seed)
    states = []
    while len(states) < n:
        rows = np.zeros((1, T.ROWS), dtype=np.int32)
        for _ in range(int(rng.integers(0, 40))):
            p = int(rng.integers(7))
            feas = np.flatnonzero(T.valid_mask_rows(rows, np.array([p]))[0])
            if feas.size == 0:
                break
            new, _, over = T.place_rows(rows, np.array([p]), np.array([rng.choice(feas)]))
            if over[0]:
                break
            rows = new
        p, n_ = (int(v) for v in rng.integers(7, size=2))
        if T.valid_mask_rows(rows, np.array([p]))[0].any():
            states.append(PlanState(rows, p, n_))
    return states


def test_param_count_near_one_million(model):
    assert 0.9e6 < model.n_params() < 1.1e6


def test_masked_sampler_only_samples_feasible_actions(model):
    """Replay every sampled action on its own candidate board: each must be feasible."""
    runner = DenoiserRunner(model)
    rng = np.random.default_rng(1)
    checked = 0
    for state in random_states(60, seed=2):
        H = 6
        pieces = np.concatenate([[state.piece, state.next_piece], rng.integers(7, size=H)])
        c = sample_masked(runner, state, 32, H, 1.0, rng, pieces)
        rows = np.repeat(state.rows, 32, axis=0)
        alive = np.ones(32, dtype=bool)
        for h in range(H):
            for k in np.flatnonzero(alive):
                feas = T.valid_mask_rows(rows[k:k + 1], pieces[h:h + 1])[0]
                if not feas.any():
                    alive[k] = False
                    continue
                assert feas[c.actions[k, h]], (h, k)
                checked += 1
                new, _, over = T.place_rows(rows[k:k + 1], pieces[h:h + 1],
                                            c.actions[k:k + 1, h])
                rows[k] = new[0]
                nxt = T.valid_mask_rows(new, pieces[h + 1:h + 2])[0]
                alive[k] = not over[0] and nxt.any()
        assert np.array_equal(c.dead, ~alive)
        assert np.array_equal(c.rows, rows)
    assert checked > 5000
    assert 0.0 < c.masked_fraction < 1.0


def test_unconstrained_sampler_produces_infeasible_actions(model):
    runner = DenoiserRunner(model)
    rng = np.random.default_rng(3)
    unusable = total = 0
    for state in random_states(20, seed=4):
        pieces = np.concatenate([[state.piece, state.next_piece], rng.integers(7, size=8)])
        actions = sample_maskgit(runner, state, 32, 8, 8, 1.0, rng)
        assert actions.shape == (32, 8) and actions.min() >= 0 and actions.max() < 40
        c = simulate(state, actions, pieces)
        unusable += int((~c.usable).sum())
        total += 32
    assert unusable / total > 0.2  # a random model asks for many illegal placements


def test_sampler_matches_model_softmax(model):
    """At h = 0 every candidate shares one distribution: frequencies match the softmax."""
    state = random_states(1, seed=5)[0]
    runner = DenoiserRunner(model)
    K = 20000
    rng = np.random.default_rng(6)
    pieces = np.array([state.piece, state.next_piece, 0], dtype=np.int64)
    c = sample_masked(runner, state, K, 1, 1.0, rng, pieces)
    cond = runner.condition(state.rows, state.piece, state.next_piece)
    l_rot, l_x = runner.logits(cond, np.zeros((1, 1), np.int64), np.zeros((1, 1), bool), 0)
    joint = (l_rot[0][:, None] + l_x[0][None, :]).reshape(40).astype(np.float64)
    feas = T.valid_mask_rows(state.rows, pieces[:1])[0]
    p = np.where(feas, np.exp(joint - joint.max()), 0.0)
    p /= p.sum()
    freq = np.bincount(c.actions[:, 0], minlength=40) / K
    assert np.all(freq[~feas] == 0)
    assert np.abs(freq - p).max() < 4 * np.sqrt(p.max() / K) + 1e-3


def test_sample_categorical_never_returns_zero_probability():
    logits = np.array([[0.0, -1e9, 0.0, -1e9]] * 1000)
    out = sample_categorical(logits, np.random.default_rng(0).random(1000))
    assert set(out.tolist()) == {0, 2}


def test_same_seed_same_candidates(model):
    state = random_states(1, seed=7)[0]
    out = []
    for _ in range(2):
        planner = DiffusionPlanner(model, K=16, H=4)
        planner.start_episode(0, 3)
        out.append(planner.sample(state).actions)
    assert np.array_equal(out[0], out[1])
    planner.start_episode(0, 4)
    assert not np.array_equal(out[0], planner.sample(state).actions)


def test_imagined_pieces_shared_and_oracle_uses_true_future(model):
    game = T.TetrisGame(5, 0)
    state = PlanState(game.rows.copy(), game.piece, game.next_piece, game.rng)
    planner = DiffusionPlanner(model, K=8, H=6, oracle_pieces=True)
    planner.start_episode(5, 0)
    pieces = planner.sample(state).pieces
    expected = [game.piece, game.next_piece]
    for _ in range(6):  # the true future, drawn by playing the real game
        game.step(int(np.flatnonzero(game.valid_actions())[0]))
        expected.append(game.next_piece)
    assert pieces.tolist() == expected


def test_horizon_above_checkpoint_is_an_error(model):
    with pytest.raises(UserError, match="exceeds the denoiser's trained horizon"):
        DiffusionPlanner(model, H=9)


def test_shorter_horizon_uses_leading_positional_embeddings(model):
    b = torch.zeros(2, 20, 10)
    p = torch.tensor([1, 2])
    tok = torch.tensor([[4] * 4, [4] * 4])
    xt = torch.tensor([[10] * 4, [10] * 4])
    with torch.no_grad():
        l_rot, l_x = model(b, p, p, tok, xt)
    assert l_rot.shape == (2, 4, 4) and l_x.shape == (2, 4, 10)


def test_maskgit_schedule_is_cosine_and_ends_unmasked():
    sched = maskgit_schedule(8, 8)
    assert sched[-1] == 0 and all(a >= b for a, b in zip(sched, sched[1:], strict=False))
    assert sched[0] == 7  # floor(8 cos(pi/16))
    assert maskgit_schedule(4, 8)[-1] == 0


def test_random_mask_only_touches_valid_positions():
    valid = torch.tensor([[True] * 8, [True] * 3 + [False] * 5])
    m = random_mask(valid.repeat(100, 1), torch.Generator().manual_seed(0))
    assert not (m & ~valid.repeat(100, 1)).any()
    assert (m.sum(1) >= 1).all()


def _cands(usable, dead):
    k = len(usable)
    return Candidates(np.zeros((k, 2), np.int64), np.zeros((k, 20), np.int32),
                      np.zeros(k, np.int64), np.array(dead), np.array(usable),
                      np.zeros(4, np.int64), 0.0)


def test_zscore_zero_variance_is_zero():
    assert np.all(zscore(np.array([3.0, 3.0, 3.0]), np.array([True, True, True])) == 0)


def test_rerank_rules():
    rollout = np.array([1.0, 5.0, -np.inf, 2.0])
    dqn = np.array([9.0, 1.0, 50.0, 3.0])
    c = _cands([True, True, False, True], [False, False, False, True])
    assert rerank(rollout, dqn, c, "heuristic", 0.05) == 1
    assert rerank(rollout, dqn, c, "hybrid", 0.0) == rerank(rollout, dqn, c, "heuristic", 0)
    assert rerank(rollout, dqn, c, "dqn", 0.05) == 0  # unusable 2 and dead 3 never win
    assert rerank(rollout, dqn, c, "hybrid", 100.0) == 0
    assert decision_regret(rollout, 1) == 0.0
    assert decision_regret(rollout, 0) == 4.0
    ties = np.array([2.0, 2.0])
    assert rerank(ties, None, _cands([True, True], [False, False]), "heuristic", 0) == 0


def test_checkpoint_round_trip_and_errors(model, tmp_path):
    path = tmp_path / "d.safetensors"
    save_denoiser(model, path, {"epochs": 1}, "abc")
    loaded, meta = load_denoiser(path)
    assert meta["dataset_sha256"] == "abc" and loaded.cfg == model.cfg
    for a, b in zip(model.state_dict().values(), loaded.state_dict().values(), strict=True):
        assert torch.equal(a, b)
    with pytest.raises(UserError, match="does not exist"):
        load_denoiser(tmp_path / "missing.safetensors")
    trunc = tmp_path / "t.safetensors"
    trunc.write_bytes(path.read_bytes()[:1000])
    with pytest.raises(UserError, match="corrupt"):
        load_denoiser(trunc)
    from safetensors.torch import save_file

    foreign = tmp_path / "f.safetensors"
    save_file({"w": torch.zeros(2)}, str(foreign), metadata={"kind": "dqn"})
    with pytest.raises(UserError, match="not a DiffTetris denoiser"):
        load_denoiser(foreign)
    small = PlanDenoiser(DenoiserConfig(horizon=8, d_model=64))
    save_denoiser(small, tmp_path / "s.safetensors", {}, None)
    data = (tmp_path / "s.safetensors").read_bytes()
    import json
    import struct

    n = struct.unpack("<Q", data[:8])[0]
    header = json.loads(data[8:8 + n])
    header["__metadata__"]["config"] = json.dumps(
        {**json.loads(header["__metadata__"]["config"]), "d_model": 128})
    raw = json.dumps(header).encode()
    (tmp_path / "m.safetensors").write_bytes(struct.pack("<Q", len(raw)) + raw + data[8 + n:])
    with pytest.raises(UserError, match="do not match the PlanDenoiser architecture"):
        load_denoiser(tmp_path / "m.safetensors")


def test_planner_decision_is_consistent(model):
    planner = DiffusionPlanner(model, K=16, H=4)
    planner.start_episode(0, 0)
    game = T.TetrisGame(0, 0)
    d = planner.plan(PlanState(game.rows.copy(), game.piece, game.next_piece))
    assert d.rollout_scores.dtype == np.float32 and d.rollout_scores.shape == (16,)
    assert d.chosen == int(np.argmax(d.rollout_scores)) and d.regret == 0.0
    assert game.valid_actions()[d.action]


def test_train_denoiser_init_continues_and_refuses_other_architectures(tmp_path, capsys):
    """--init starts from a checkpoint's weights; a mismatched one is refused before any run."""
    import sqlite3

    from helpers import run_cli

    def run(argv: list[str]) -> int:
        return run_cli(argv, capsys)[0]

    db, data = tmp_path / "r.db", tmp_path / "d.npz"
    assert run(["gen-data", "--episodes", "2", "--max-steps", "12", "--horizon", "4",
                "--out", str(data), "--db", str(db)]) == 0
    small = dict(d_model=32, n_layers=1, n_heads=2, d_ff=64)
    torch.manual_seed(3)
    start = PlanDenoiser(DenoiserConfig(horizon=4, **small))
    save_denoiser(start, tmp_path / "start.safetensors", {}, None)
    args = ["train-denoiser", "--data", str(data), "--epochs", "1", "--batch-size", "8",
            "--d-model", "32", "--layers", "1", "--heads", "2", "--ff", "64", "--threads", "1",
            "--lr", "1e-9", "--db", str(db)]
    assert run([*args, "--init", str(tmp_path / "start.safetensors"),
                "--out", str(tmp_path / "cont.safetensors")]) == 0
    cont, _ = load_denoiser(tmp_path / "cont.safetensors")
    for a, b in zip(start.state_dict().values(), cont.state_dict().values(), strict=True):
        assert torch.allclose(a, b, atol=1e-6)  # lr 1e-9: still the initial weights
    runs = sqlite3.connect(db).execute("SELECT COUNT(*) FROM runs").fetchone()[0]
    assert run([*args[:-2], "--d-model", "64", "--db", str(db),
                "--init", str(tmp_path / "start.safetensors"),
                "--out", str(tmp_path / "bad.safetensors")]) == 2
    assert sqlite3.connect(db).execute("SELECT COUNT(*) FROM runs").fetchone()[0] == runs
    assert not (tmp_path / "bad.safetensors").exists()
