"""The critic learning from a teacher's steps (``train-dqn --demos``): the transitions a
dataset gives, the mixed batches, and the command line."""

from __future__ import annotations

import json
import sqlite3

import numpy as np
import pytest

from difftetris_cli.cli import main
from difftetris_cli.game import engine as T
from difftetris_cli.game.dataset import DatasetError, load_dataset
from difftetris_cli.game.training import demo_transitions
from difftetris_cli.planning import dqn_training as DT
from difftetris_cli.runs.registry import sha256_file

from .test_critic import TINY_CLI


def test_demo_transitions_are_the_teachers_consecutive_steps(dataset):
    """Transition i's next state is the dataset's own next step of the same episode
    (its board, current and next piece), found by (episode, step) in a dict rather than
    by ``demo_transitions``' sort; rewards are ``placement_reward`` of the recorded boards;
    the last step of an episode that reached its cap is left out."""
    arrays, _ = load_dataset(str(dataset))
    by_step = {(int(e), int(s)): i for i, (e, s) in enumerate(zip(arrays["episode"],
                                                                   arrays["step"], strict=True))}
    for kind in T.REWARDS:
        d = demo_transitions(arrays, kind)
        rows = T.pack_rows(arrays["boards"])
        kept = [i for i in range(len(rows)) if (int(arrays["episode"][i]),
                                                int(arrays["step"][i]) + 1) in by_step]
        assert len(d["action"]) == len(kept) > 0  # no game over in these 16-step episodes
        assert not d["terminal"].any()
        for j, i in enumerate(kept):
            nxt = by_step[(int(arrays["episode"][i]), int(arrays["step"][i]) + 1)]
            assert d["rows"][j].tolist() == rows[i].tolist()
            assert d["action"][j] == arrays["actions"][i, 0]
            assert d["next_rows"][j].tolist() == rows[nxt].tolist()
            assert d["next_piece"][j] == arrays["pieces"][nxt]
            assert d["next_next_piece"][j] == arrays["next_pieces"][nxt]
            assert d["next_mask"][j].tolist() == T.valid_mask_rows(
                rows[nxt:nxt + 1], arrays["pieces"][nxt:nxt + 1])[0].tolist()
        lines = T.play_step(rows[kept], arrays["pieces"][kept].astype(np.int64),
                            arrays["actions"][kept, 0].astype(np.int64)).lines
        want = T.placement_reward(kind, rows[kept], d["next_rows"], lines,
                                  np.zeros(len(kept), bool))
        np.testing.assert_array_equal(d["reward"], want.astype(np.float32))
        perm = np.random.default_rng(1).permutation(len(rows))  # the windows in any order
        shuffled = demo_transitions({k: v[perm] for k, v in arrays.items()}, kind)
        assert all(np.array_equal(shuffled[k], d[k]) for k in d)


def test_a_game_over_step_is_a_terminal_demo(dataset):
    """The step that tops out ends the game: kept, terminal, nothing feasible after it,
    the env reward's -10 in its reward."""
    arrays, _ = load_dataset(str(dataset))
    arrays = {k: v[:1].copy() for k, v in arrays.items()}
    board = np.zeros((20, 10), bool)
    board[1:, :9] = True  # a flat I on top (action 0) locks in row 0: a top-out
    arrays["boards"][0], arrays["pieces"][0], arrays["actions"][0, 0] = board, 0, 0
    arrays["valid"][0, 1:] = False
    d = demo_transitions(arrays, "env")
    assert d["terminal"].tolist() == [True] and not d["next_mask"].any()
    assert d["reward"].tolist() == [pytest.approx(0.2 - 10.0)]


def test_demo_transitions_refuse_what_they_cannot_use(dataset):
    arrays, _ = load_dataset(str(dataset))
    anonymous = {k: v for k, v in arrays.items() if k != "step"}
    with pytest.raises(DatasetError, match="dataset x does not say which episode and step"):
        demo_transitions(anonymous, source="dataset x")
    bad = {k: v.copy() for k, v in arrays.items()}
    bad["boards"][0] = True  # a full board: no action is feasible
    with pytest.raises(DatasetError, match="window 0 plays an infeasible action"):
        demo_transitions(bad)
    moved = {k: v.copy() for k, v in arrays.items()}
    moved["boards"][3, 19] = ~moved["boards"][3, 19]  # not what step 2 left
    with pytest.raises(DatasetError, match="not the one its previous step's placement"):
        demo_transitions(moved)


def test_batches_mix_the_demos_at_their_share():
    own, demos = DT.ReplayBuffer(50), DT.ReplayBuffer(50)
    for buf, tag in ((own, 1), (demos, 2)):
        n = 30
        buf.add(np.zeros((n, T.ROWS)), np.zeros(n), np.zeros(n), np.full(n, tag),
                np.zeros(n), np.zeros((n, T.ROWS)), np.zeros(n), np.zeros((n, 40), bool),
                np.zeros(n, bool))
    for fraction, n_demo in ((0.25, 4), (0.0, 0), (1.0, 16), (0.5, 8)):
        batch = DT.sample_batch(own, demos, 16, fraction, np.random.default_rng(0))
        assert (batch["action"] == 2).sum() == n_demo and len(batch["action"]) == 16
    again = DT.sample_batch(own, demos, 16, 0.25, np.random.default_rng(0))
    assert again["action"].tolist() == DT.sample_batch(
        own, demos, 16, 0.25, np.random.default_rng(0))["action"].tolist()
    assert (DT.sample_batch(own, None, 16, 0.25, np.random.default_rng(0))["action"] == 1).all()


def test_train_dqn_with_demos_records_them_and_differs_from_without(tmp_path, capsys,
                                                                      dataset):
    db = tmp_path / "runs.db"
    outs = {}
    for name, extra in (("plain", []), ("demos", ["--demos", str(dataset),
                                                  "--demo-fraction", "0.5"])):
        out = tmp_path / f"{name}.safetensors"
        main(["train-dqn", "--out", str(out), "--db", str(db), "--reward", "points",
              *TINY_CLI, *extra])
        outs[name] = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    side = json.loads((tmp_path / "demos.json").read_text())
    assert side["config"]["demos"] == str(dataset)
    assert side["config"]["demos_sha256"] == sha256_file(dataset)
    assert side["metrics"]["demo_transitions"] > 0
    plain = json.loads((tmp_path / "plain.json").read_text())
    assert "demos" not in plain["config"] and "demo_fraction" not in plain["config"]
    assert outs["plain"]["sha256"] != outs["demos"]["sha256"]
    con = sqlite3.connect(db)
    configs = [json.loads(c) for (c,) in con.execute("SELECT config FROM runs ORDER BY rowid")]
    assert configs[1]["demos_sha256"] == sha256_file(dataset) and "demos" not in configs[0]


@pytest.mark.parametrize("args, message", [
    (["--demo-fraction", "0.5"], "--demo-fraction needs --demos"),
    (["--demos", "/nonexistent.npz"], "does not exist"),
    (["--demos", "DATA", "--demo-fraction", "1.5"], "--demo-fraction must be in"),
])
def test_bad_demo_options_are_one_line_errors(tmp_path, capsys, dataset, args, message):
    args = [str(dataset) if a == "DATA" else a for a in args]
    with pytest.raises(SystemExit) as exc:
        main(["train-dqn", "--out", str(tmp_path / "q.safetensors"),
              "--db", str(tmp_path / "runs.db"), *TINY_CLI, *args])
    assert exc.value.code == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("Error:") and message in err and "\n" not in err
    assert not (tmp_path / "runs.db").exists()
