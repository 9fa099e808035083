"""The DQN critic: masking, replay, target sync, checkpoints, determinism, CLI."""

from __future__ import annotations

import json
import sqlite3

import numpy as np
import pytest
import torch

from difftetris_cli import weights
from difftetris_cli.cli import main
from difftetris_cli.errors import UserError
from difftetris_cli.game import engine as T
from difftetris_cli.game import training as G
from difftetris_cli.planning import critic as D
from difftetris_cli.planning import dqn_training as DT
from difftetris_cli.planning.base import PlanState
from difftetris_cli.planning.checkpoints import read_metadata

TINY_MODEL = D.DQNConfig(conv_channels=(4,), row_channels=2, col_channels=8, piece_emb=4,
                         hidden=8)
O_PIECE = T.PIECE_NAMES.index("O")


def tiny_train_config(**kw) -> DT.DQNTrainConfig:
    base = dict(steps=256, num_envs=4, replay_size=200, batch_size=16, learning_starts=32,
                train_frequency=4, target_sync=10, metrics_interval=64, max_steps=40,
                model=TINY_MODEL)
    base.update(kw)
    return DT.DQNTrainConfig(**base)


class FixedQ(D.QNetwork):
    """A network whose output is a fixed (40,) vector, to test masking by hand."""

    def __init__(self, q: np.ndarray):
        super().__init__(TINY_MODEL)
        self.fixed = torch.as_tensor(q, dtype=torch.float32)

    def forward(self, boards, pieces, next_pieces):
        return self.fixed.expand(boards.shape[0], -1).clone()


# ------------------------------------------------------------------ masking
def test_td_target_never_bootstraps_from_an_infeasible_action():
    q_next = torch.tensor([[100.0, 1.0, 3.0, -5.0], [7.0, 2.0, 50.0, 0.0]])
    mask = torch.tensor([[False, True, True, False], [True, True, False, True]])
    reward = torch.tensor([1.0, -1.0])
    terminal = torch.tensor([False, False])
    y = DT.td_target(reward, q_next, mask, terminal, gamma=0.5)
    assert y.tolist() == pytest.approx([1.0 + 0.5 * 3.0, -1.0 + 0.5 * 7.0])
    # double DQN: the online net picks among feasible actions only, the target values it
    online = torch.tensor([[0.0, 9.0, 1.0, 99.0], [0.0, 5.0, 99.0, 1.0]])
    y = DT.td_target(reward, q_next, mask, terminal, gamma=0.5, next_q_online=online)
    assert y.tolist() == pytest.approx([1.0 + 0.5 * 1.0, -1.0 + 0.5 * 2.0])


def test_td_target_terminal_and_no_feasible_next_action_bootstrap_nothing():
    q_next = torch.tensor([[5.0, 6.0], [5.0, 6.0]])
    mask = torch.tensor([[True, True], [False, False]])
    y = DT.td_target(torch.tensor([2.0, 3.0]), q_next, mask, torch.tensor([True, False]), 0.9)
    assert y.tolist() == pytest.approx([2.0, 3.0])


def test_critic_values_take_the_max_over_feasible_actions_only():
    q = np.arange(T.N_ACTIONS, dtype=np.float32)
    q[9] = q[10:] = 1e6  # the O piece has only actions 0..8
    critic = D.DQNCritic(FixedQ(q))
    rows = np.zeros((3, T.ROWS), dtype=np.int32)
    rows[2, :4] = T.FULL_ROW  # nothing fits: a dead board
    pieces = np.array([O_PIECE, T.PIECE_NAMES.index("I"), O_PIECE])
    values = critic.values(rows, pieces, np.zeros(3, dtype=np.int64))
    assert values.dtype == np.float32 and values.shape == (3,)
    assert values[0] == 8.0
    assert values[1] == 1e6  # I: vertical at x = 9 (action 19) is feasible
    assert values[2] == D.NO_MOVE_VALUE
    assert critic.q_values(rows, pieces, pieces).shape == (3, T.N_ACTIONS)


def test_greedy_planner_acts_on_feasible_argmax_and_records_candidates():
    q = np.zeros(T.N_ACTIONS, dtype=np.float32)
    q[[9, 20]] = 50.0  # infeasible for O
    q[[3, 5]] = 2.0  # tie: lowest id wins
    planner = D.DQNPlanner(D.DQNCritic(FixedQ(q)))
    d = planner.plan(PlanState(np.zeros((1, T.ROWS), dtype=np.int32), O_PIECE, 0))
    assert d.action == d.chosen == 3
    assert d.n_usable == 9 and d.masked_fraction == pytest.approx(31 / 40)
    assert np.isfinite(d.rollout_scores[:9]).all() and np.isneginf(d.rollout_scores[9:]).all()
    assert np.isneginf(d.dqn_values[9:]).all() and d.dqn_values[3] == 2.0
    assert d.rollout_scores.dtype == np.float32 and d.regret >= 0.0
    best = float(d.rollout_scores.max())
    assert d.regret == pytest.approx(best - float(d.rollout_scores[3]))


# ------------------------------------------------------------------ replay, rewards, games
def _add(buf: DT.ReplayBuffer, start: int, n: int) -> None:
    ids = np.arange(start, start + n)
    rows = np.tile(ids[:, None], (1, T.ROWS))
    buf.add(rows, ids % 7, ids % 7, ids % 40, ids.astype(np.float32), rows, ids % 7,
            np.ones((n, T.N_ACTIONS), bool), np.zeros(n, bool))


def test_replay_buffer_wraps_around_and_keeps_the_newest():
    buf = DT.ReplayBuffer(5)
    _add(buf, 0, 3)
    assert len(buf) == 3 and buf.pos == 3
    _add(buf, 3, 4)  # 3, 4 fill the end, 5, 6 overwrite slots 0, 1
    assert len(buf) == 5 and buf.pos == 2
    assert buf.reward.tolist() == [5.0, 6.0, 2.0, 3.0, 4.0]
    assert buf.rows[:, 0].tolist() == [5, 6, 2, 3, 4]
    _add(buf, 10, 12)  # more than the capacity in one call
    assert sorted(buf.reward.tolist()) == [17.0, 18.0, 19.0, 20.0, 21.0]
    batch = buf.sample(64, np.random.default_rng(0))
    assert set(batch["reward"].tolist()) <= {17.0, 18.0, 19.0, 20.0, 21.0}
    assert (batch["rows"][:, 0] == batch["reward"]).all()


def test_shaped_reward_by_hand():
    rows = np.zeros((1, T.ROWS), dtype=np.int32)
    after, lines, _ = T.place_rows(rows, np.array([0]), np.array([0]))  # flat I at x = 0
    # heights 1 1 1 1 0 ...: d(height) = 4, d(bump) = 1, no hole
    r = T.shaped_reward(rows, after, lines, np.array([False]))
    assert r[0] == pytest.approx(-0.05 * 4 - 0.02 * 1)
    rows[0, T.ROWS - 1] = T.FULL_ROW & ~0b1111  # I at x = 0 completes the bottom row
    after, lines, _ = T.place_rows(rows, np.array([0]), np.array([0]))
    r = T.shaped_reward(rows, after, lines, np.array([True]))
    assert lines[0] == 1
    assert r[0] == pytest.approx(2.0 - 0.05 * (0 - 6) - 0.02 * (0 - 1) - 10.0)


def test_training_games_follow_the_real_game():
    games = G.TrainGames(1, seed=3, max_steps=50, reward="env")
    game = T.TetrisGame(3 + G.TRAIN_SEED_OFFSET, 0, max_steps=50)
    rng = np.random.default_rng(1)
    for _ in range(200):
        mask = games.valid_mask()
        assert (mask[0] == game.valid_actions()).all()
        a = int(D.masked_argmax(rng.random(mask.shape), mask)[0])
        out = games.step(np.array([a]))
        res = game.step(a)
        assert out["reward"][0] == pytest.approx(res.reward)
        assert bool(out["terminal"][0]) == (res.termination == "game_over")
        if res.done:
            assert out["finished"] == [(game.score, game.steps)]
            break
        assert (out["next_rows"][0] == game.rows[0]).all()
        assert out["next_piece"][0] == game.piece
    assert game.done


# ------------------------------------------------------------------ target sync, determinism
def test_sync_target_copies_weights():
    online, target = D.QNetwork(TINY_MODEL), D.QNetwork(TINY_MODEL)
    DT.sync_target(target, online)
    for a, b in zip(online.parameters(), target.parameters(), strict=True):
        assert torch.equal(a, b)
    with torch.no_grad():
        next(online.parameters()).add_(1.0)
    assert not torch.equal(next(online.parameters()), next(target.parameters()))


def test_training_syncs_the_target_every_target_sync_updates(monkeypatch):
    calls = []
    real = DT.sync_target
    monkeypatch.setattr(DT, "sync_target", lambda t, o: (calls.append(1), real(t, o)))
    result = DT.train_dqn(tiny_train_config())
    assert result["updates"] > 10
    assert len(calls) == result["updates"] // 10


def _weights(path) -> dict[str, torch.Tensor]:
    from safetensors.torch import load_file

    return load_file(str(path))


def test_training_is_deterministic_for_a_seed(tmp_path):
    paths = []
    for i, seed in enumerate((5, 5, 6)):
        paths.append(tmp_path / f"q{i}.safetensors")
        DT.train_dqn(tiny_train_config(seed=seed, reward="shaped", out=str(paths[-1])))
    a, b, c = (_weights(p) for p in paths)
    assert a.keys() == b.keys()
    assert all(torch.equal(a[k], b[k]) for k in a)
    assert paths[0].read_bytes() == paths[1].read_bytes()
    assert not all(torch.equal(a[k], c[k]) for k in a)


# ------------------------------------------------------------------ checkpoints
def test_save_load_round_trip(tmp_path):
    net = D.QNetwork(TINY_MODEL)
    path = tmp_path / "q.safetensors"
    D.save_dqn(net, path, train={"steps": 1})
    loaded = D.load_dqn(path)
    assert loaded.config == TINY_MODEL
    meta = read_metadata(path, "dqn")
    assert meta["kind"] == "dqn" and json.loads(meta["train"]) == {"steps": 1}
    rows = np.random.default_rng(0).integers(0, 1 << 10, size=(6, T.ROWS)).astype(np.int32)
    rows[:, :4] = 0
    pieces = np.arange(6) % 7
    q1 = D.DQNCritic(net).q_values(rows, pieces, pieces[::-1])
    q2 = D.DQNCritic(loaded).q_values(rows, pieces, pieces[::-1])
    np.testing.assert_array_equal(q1, q2)
    dense = D.DQNConfig(conv_channels=(4, 4), head="dense", hidden=8)
    D.save_dqn(D.QNetwork(dense), path)
    assert D.load_dqn(path).config == dense


def test_a_loaded_critic_knows_the_reward_and_discount_it_was_trained_on(tmp_path):
    """``load_critic`` reads ``reward`` and ``gamma`` from the training options: what mpc
    sums along a plan. A file that names no reward is taken as the default (shaped); an
    unknown reward is refused in one line."""
    path = tmp_path / "q.safetensors"
    D.save_dqn(D.QNetwork(TINY_MODEL), path, train={"reward": "env", "gamma": 0.97})
    critic = D.load_critic(path)
    assert (critic.reward, critic.gamma) == ("env", 0.97)
    D.save_dqn(D.QNetwork(TINY_MODEL), path, train={"steps": 1})
    assert (D.load_critic(path).reward, D.load_critic(path).gamma) == ("shaped", None)
    D.save_dqn(D.QNetwork(TINY_MODEL), path, train={"reward": "lines"})
    with pytest.raises(UserError, match="unknown reward 'lines'"):
        D.load_critic(path)
    from safetensors.torch import load_file, save_file

    meta = read_metadata(path, "dqn") | {"train": "[1]"}  # valid JSON, not options
    save_file(load_file(str(path)), str(path), metadata=meta)
    with pytest.raises(UserError, match="unreadable training options"):
        D.load_critic(path)
    shipped = D.load_critic(weights.resolve("dqn", "dqn"))
    assert (shipped.reward, shipped.gamma) == ("shaped", 0.9)


def test_load_errors_are_one_line_user_errors(tmp_path):
    from safetensors.torch import save_file

    with pytest.raises(UserError, match="does not exist"):
        D.load_dqn(tmp_path / "missing.safetensors")
    good = tmp_path / "q.safetensors"
    D.save_dqn(D.QNetwork(TINY_MODEL), good)
    data = good.read_bytes()
    for name, blob in (("truncated", data[: len(data) // 2]), ("header", data[:20]),
                       ("garbage", b"not a checkpoint at all")):
        bad = tmp_path / f"{name}.safetensors"
        bad.write_bytes(blob)
        with pytest.raises(UserError, match="truncated or corrupt") as err:
            D.load_dqn(bad)
        assert "\n" not in str(err.value)
    other = tmp_path / "denoiser.safetensors"
    save_file({"w": torch.zeros(2)}, str(other), metadata={"kind": "denoiser"})
    with pytest.raises(UserError, match="'denoiser' checkpoint, not a DQN critic"):
        D.load_dqn(other)
    bare = tmp_path / "bare.safetensors"
    save_file({"w": torch.zeros(2)}, str(bare))
    with pytest.raises(UserError, match="without a 'kind'"):
        D.load_dqn(bare)
    mismatched = tmp_path / "mismatch.safetensors"
    tensors = {k: v.contiguous() for k, v in D.QNetwork(TINY_MODEL).state_dict().items()}
    bigger = D.DQNConfig(conv_channels=(8,), row_channels=2, col_channels=8, piece_emb=4,
                         hidden=8)
    save_file(tensors, str(mismatched), metadata={
        "kind": "dqn", "config": json.dumps(bigger.to_dict()), "train": "{}"})
    with pytest.raises(UserError, match="does not match its architecture") as err:
        D.load_dqn(mismatched)
    assert "\n" not in str(err.value)


# ------------------------------------------------------------------ the command line
TINY_CLI = ["--steps", "256", "--num-envs", "4", "--replay-size", "200", "--batch-size", "16",
            "--learning-starts", "32", "--train-frequency", "4", "--target-sync", "10",
            "--metrics-interval", "64", "--max-steps", "40", "--conv-channels", "4",
            "--row-channels", "2", "--col-channels", "8", "--piece-emb", "4", "--hidden", "8"]


def test_train_dqn_cli_then_eval_planner_dqn(tmp_path, capsys):
    out, db = tmp_path / "critic.safetensors", tmp_path / "runs.db"
    main(["train-dqn", "--out", str(out), "--db", str(db), "--seed", "1", *TINY_CLI])
    summary = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert summary["out"] == str(out) and out.is_file()
    sidecar = json.loads(out.with_suffix(".json").read_text())
    assert sidecar["run_id"] == summary["run_id"] and sidecar["config"]["steps"] == 256
    assert "recent_score" in sidecar["metrics"]
    con = sqlite3.connect(db)
    cmd, status, config = con.execute("SELECT command, status, config FROM runs").fetchone()
    assert (cmd, status) == ("train-dqn", "complete")
    assert json.loads(config)["model"]["col_channels"] == 8
    kind, run_id, sha = con.execute("SELECT kind, run_id, sha256 FROM artifacts").fetchone()
    assert (kind, run_id, sha) == ("dqn", summary["run_id"], summary["sha256"])
    keys = {k for (k,) in con.execute("SELECT DISTINCT key FROM metrics")}
    assert {"loss", "q_mean", "epsilon", "episode_score", "episode_length"} <= keys

    main(["eval", "--planner", "dqn", "--dqn", str(out), "--episodes", "2", "--max-steps",
          "15", "--db", str(db)])
    result = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert result["episodes"] == 2
    rows = con.execute("SELECT action, chosen, dqn_values, rollout_scores, regret, n_usable "
                       "FROM decisions WHERE run_id = ?", [result["run_id"]]).fetchall()
    assert len(rows) == sum(r for (r,) in con.execute(
        "SELECT steps FROM episodes WHERE run_id = ?", [result["run_id"]]))
    for action, chosen, dqn_blob, rollout_blob, regret, n_usable in rows:
        q = np.frombuffer(dqn_blob, dtype="<f4")
        rollout = np.frombuffer(rollout_blob, dtype="<f4")
        assert action == chosen == int(np.argmax(q)) and regret >= 0.0
        assert q.shape == rollout.shape == (40,)
        assert (np.isfinite(q) == np.isfinite(rollout)).all() and n_usable == np.isfinite(q).sum()
    cfg = json.loads(con.execute("SELECT config FROM runs WHERE run_id = ?",
                                 [result["run_id"]]).fetchone()[0])
    assert cfg["dqn_sha256"] == summary["sha256"]


@pytest.mark.parametrize("args, message", [
    (["--steps", "0"], "--steps must be a positive integer"),
    (["--gamma", "1.5"], "--gamma must be in"),
    (["--reward", "dense"], "--reward must be one of env, shaped"),
    (["--conv-channels", "a,b"], "--conv-channels must be comma-separated"),
    (["--out", "/nonexistent-folder/q.safetensors"], "does not exist"),
])
def test_train_dqn_cli_rejects_bad_options(tmp_path, capsys, args, message):
    argv = ["train-dqn", "--db", str(tmp_path / "runs.db"), *TINY_CLI]
    if "--out" not in args:
        argv += ["--out", str(tmp_path / "q.safetensors")]
    with pytest.raises(SystemExit) as exc:
        main(argv + args)
    assert exc.value.code == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("Error:") and message in err and "\n" not in err
    assert not (tmp_path / "runs.db").exists()


def test_eval_refuses_a_checkpoint_of_another_kind(tmp_path, capsys):
    from safetensors.torch import save_file

    other = tmp_path / "denoiser.safetensors"
    save_file({"w": torch.zeros(2)}, str(other), metadata={"kind": "denoiser"})
    with pytest.raises(SystemExit) as exc:
        main(["eval", "--planner", "dqn", "--dqn", str(other), "--episodes", "1",
              "--db", str(tmp_path / "runs.db")])
    assert exc.value.code == 2
    assert "not a DQN critic" in capsys.readouterr().err
