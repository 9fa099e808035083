"""The learned value of the future: features, returns, training data from the registry,
checkpoints, the ``value`` rerank against a slow reference, and the CLI's refusals."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch
from helpers import connect, run_cli
from reference import (
    column_heights,
    cumulative_wells,
    place,
    random_play_board,
    to_lists,
    valid_actions,
)

from difftetris_cli.evaluation.config import EvalConfig
from difftetris_cli.game import engine as T
from difftetris_cli.game.value_features import FEATURE_NAMES, reachable_ready, value_features
from difftetris_cli.planning.base import PlanState
from difftetris_cli.planning.causal.model import PlanModelV2, PlanModelV2Config
from difftetris_cli.planning.causal.planner import PlannerV2
from difftetris_cli.planning.checkpoints import CheckpointError
from difftetris_cli.planning.value.model import (
    ValueConfig,
    ValueModel,
    ValueNet,
    load_value,
    load_value_net,
    save_value,
)
from difftetris_cli.planning.value.training import returns, split_games
from difftetris_cli.runs.value_data import load_games


def _boards(n: int = 12) -> np.ndarray:
    return np.stack([random_play_board(s, 6 + 3 * s) for s in range(n)])


# ---------------------------------------------------------------------------- features
def _ref_features(board: list[list[bool]]) -> dict[str, float]:
    heights = column_heights(board)
    out: dict[str, float] = {}
    for c in range(10):
        out[f"height_{c}"] = heights[c]
        top = 20 - heights[c]
        out[f"holes_{c}"] = sum(1 for i in range(top, 20) if not board[i][c])
    ready = [all(board[i][c] for c in range(9)) and not board[i][9] for i in range(20)]
    out["ready_rows"] = sum(ready)
    first = next((i for i in range(20) if board[i][9]), 20)
    out["reachable_ready"] = sum(ready[i] for i in range(first - 4, first)) if first >= 4 else 0
    masked = [row[:9] + [True] for row in board]
    out["wells"] = cumulative_wells(masked)
    out["well_cells"] = sum(board[i][9] for i in range(20))
    out["max_height_outside_well"] = max(heights[:9])
    out["bumpiness"] = sum(abs(heights[c] - heights[c + 1]) for c in range(9))
    out["height_sum"] = sum(heights)
    out["max_height"] = max(heights)
    out["cells"] = sum(sum(row) for row in board)
    return out


def test_value_features_match_the_per_cell_reference():
    boards = _boards()
    feats = value_features(T.pack_rows(boards))
    assert feats.shape == (len(boards), len(FEATURE_NAMES))
    for b, row in zip(boards, feats, strict=True):
        ref = _ref_features(to_lists(b))
        got = dict(zip(FEATURE_NAMES, row.tolist(), strict=True))
        for name, value in ref.items():
            assert got[name] == pytest.approx(value), name
        phase = 2 * np.pi * (ref["cells"] % 40) / 40
        assert got["phase_sin"] == pytest.approx(np.sin(phase), abs=1e-6)


def test_reachable_ready_counts_the_lines_an_i_in_the_well_clears():
    board = np.zeros((20, 10), bool)
    board[16:, :9] = True  # four ready rows, the well open: a tetris
    rows = T.pack_rows(board[None])
    assert reachable_ready(rows)[0] == 4
    # the I really clears four lines there (vertical I, x = 9: action 1 * 10 + 9)
    _, lines, _ = place(to_lists(board), 0, 19)
    assert lines == 4
    board[15, 9] = True  # the well covered above the ready rows: nothing reachable
    assert reachable_ready(T.pack_rows(board[None]))[0] == 0
    board[15, 9] = False
    board[18, 4] = False  # one of the rows is no longer ready: three lines
    assert reachable_ready(T.pack_rows(board[None]))[0] == 3


# ---------------------------------------------------------------------------- returns
def test_truncated_returns_match_a_loop():
    rng = np.random.default_rng(0)
    pts = rng.choice([0, 0, 0, 2, 5, 15, 60], size=57)
    for steps in (1, 5, 40, 100):
        want = [sum(pts[t:t + steps]) for t in range(len(pts))]
        assert returns(pts, steps).tolist() == want


def test_split_games_keeps_each_game_on_one_side():
    game = np.repeat(np.arange(10), 7)
    tr, va = split_games(game, 0.3, 0)
    assert set(game[tr]).isdisjoint(set(game[va]))
    assert len(set(game[va])) == 3 and len(tr) + len(va) == len(game)
    died = (game >= 7).astype(int)  # games 7-9 died: one of them is held out, as 2 of 0-6
    tr, va = split_games(game, 0.3, 0, died)
    assert len(set(game[va]) & {7, 8, 9}) == 1 and len(set(game[va]) - {7, 8, 9}) == 2


# ---------------------------------------------------------------------------- registry data
@pytest.fixture(scope="module")
def games_db(tmp_path_factory) -> tuple[Path, str]:
    """Two expert episodes, one stopped by the cap (30 placements), seed 3."""
    from difftetris_cli.cli import main

    folder = tmp_path_factory.mktemp("games")
    db = folder / "g.db"
    try:
        main(["eval", "--planner", "expert", "--episodes", "2", "--max-steps", "30",
              "--seed", "3", "--db", str(db), "--format", "json"])
    except SystemExit:
        pass
    import sqlite3

    run_id = sqlite3.connect(db).execute("SELECT run_id FROM runs").fetchone()[0]
    return db, run_id


def test_games_from_the_registry_have_exact_returns_and_drop_cut_windows(games_db):
    import sqlite3

    db, run_id = games_db
    steps = 10
    games = load_games([(str(db), run_id)], steps)
    conn = sqlite3.connect(db)
    eps = conn.execute("SELECT episode, steps, termination FROM episodes ORDER BY episode"
                       ).fetchall()
    expected_rows = 0
    for ep, n, term in eps:
        pts = [p for (p,) in conn.execute("SELECT points FROM decisions WHERE run_id = ? AND "
                                          "episode = ? ORDER BY step", (run_id, ep))]
        keep = n - steps + 1 if term == "max_steps" else n
        expected_rows += keep
        sel = games.game == ep
        assert games.step[sel].tolist() == list(range(keep))
        assert games.target[sel].tolist() == [sum(pts[t:t + steps]) for t in range(keep)]
        assert (games.left[sel] == -1).all() == (term == "max_steps")
    assert len(games.target) == expected_rows
    assert games.runs[0]["run_id"] == run_id and len(games.runs[0]["sha256"]) == 64
    again = load_games([(str(db), run_id)], steps)
    assert again.runs[0]["sha256"] == games.runs[0]["sha256"]


def test_train_value_records_its_sources_and_gives_the_same_bytes_twice(tmp_path, capsys,
                                                                       games_db):
    db, run_id = games_db
    outs = []
    for i in range(2):
        out = tmp_path / f"v{i}.safetensors"
        code, stdout, err = run_cli(["train-value", "--from-db", db, "--run", run_id, "--db",
                                     tmp_path / "t.db", "--out", out, "--steps", "8",
                                     "--epochs", "2", "--hidden", "16"], capsys)
        assert code == 0, err
        outs.append(json.loads(stdout))
    assert outs[0]["sha256"] == outs[1]["sha256"]
    meta = json.loads((tmp_path / "v0.json").read_text())
    assert meta["sources"][0]["run_id"] == run_id
    net = load_value_net(tmp_path / "v0.safetensors")
    assert net.config.steps == 8 and net.config.hidden == (16,)


def test_train_value_refuses_unknown_runs_and_non_eval_runs(tmp_path, capsys, games_db):
    db, _ = games_db
    code, _, err = run_cli(["train-value", "--from-db", db, "--run", "nope", "--db",
                            tmp_path / "t.db", "--out", tmp_path / "v.safetensors"], capsys)
    assert code == 2 and "no run with id 'nope'" in err and len(err.strip().splitlines()) == 1
    code, _, err = run_cli(["train-value", "--db", tmp_path / "t.db",
                            "--out", tmp_path / "v.safetensors"], capsys)
    assert code == 2 and "--run" in err


# ---------------------------------------------------------------------------- checkpoints
def test_value_checkpoint_round_trip_and_refusals(tmp_path):
    torch.manual_seed(0)
    net = ValueNet(ValueConfig(steps=12, hidden=(8, 8)))
    path = tmp_path / "v.safetensors"
    save_value(net, path, {"x": 1})
    back = load_value(path)
    rows = T.pack_rows(_boards(4))
    with torch.no_grad():
        want = net(torch.from_numpy(value_features(rows))).numpy()
    assert np.array_equal(back.pair_values(rows).reshape(4, 49), want.astype(np.float64))
    pieces, nxt = np.array([0, 3, 6, 2]), np.array([1, 1, 5, 0])
    assert np.array_equal(back.values(rows, pieces, nxt), want[np.arange(4), pieces * 7 + nxt])
    assert np.allclose(back.afterstate(rows), want.mean(axis=1))
    from helpers import foreign_safetensors, truncated_copy

    with pytest.raises(CheckpointError, match="not a DiffTetris value model"):
        load_value_net(foreign_safetensors(tmp_path / "f.safetensors", "dqn"))
    with pytest.raises(CheckpointError, match="truncated or corrupt"):
        load_value_net(truncated_copy(path, tmp_path / "t.safetensors"))


# ---------------------------------------------------------------------------- the rerank
def _tiny_v2(horizon: int = 4) -> PlanModelV2:
    torch.manual_seed(0)
    return PlanModelV2(PlanModelV2Config(horizon=horizon, d_model=32, n_layers=1, n_heads=2,
                                         d_ff=32)).eval()


def _value_model(seed: int = 1) -> ValueModel:
    torch.manual_seed(seed)
    net = ValueNet(ValueConfig(steps=10, hidden=(16,)))
    with torch.no_grad():  # values of a few tens of points, as a trained model's
        net.target_scale.fill_(30.0)
        net.mean.copy_(torch.from_numpy(value_features(T.pack_rows(_boards(8))).mean(0)))
    return ValueModel(net.eval())


def _ref_value_h2(board: np.ndarray, piece: int, nxt: int, plan: tuple[int, int],
                  vm: ValueModel, penalty: float) -> float:
    """One candidate, by the per-cell rules: its points, then V at the board it leaves
    averaged over the 7 x 7 pieces to come (a piece with no placement: the death)."""
    b, points, dead = to_lists(board), 0, False
    for p, a in ((piece, plan[0]), (nxt, plan[1])):
        if not valid_actions(b, p)[a]:
            return -np.inf
        b, lines, over = place(b, p, a)
        points += {0: 0, 1: 2, 2: 5, 3: 15, 4: 60}[lines]
        if over:
            dead = True
            break
        if p == piece and not any(valid_actions(b, nxt)):
            dead = True
            break
    if dead:
        return points - penalty
    rows = T.pack_rows(np.array(b, bool)[None])
    total = 0.0
    for c in range(7):
        if not any(valid_actions(b, c)):
            total += -penalty
            continue
        total += float(np.mean([vm.values(rows, [c], [n])[0] for n in range(7)]))
    return points + total / 7


def test_value_rerank_h2_matches_the_slow_reference():
    from difftetris_cli.planning.causal.sampler import sample_plans_v2

    vm = _value_model()
    planner = PlannerV2(_tiny_v2(), K=8, H=2, rerank="value", value=vm)
    checked = 0
    for seed in range(3):
        board = random_play_board(10 + seed, 12 + 4 * seed)
        state = PlanState(T.pack_rows(board[None]).astype(np.int32), seed % 7, (seed + 3) % 7)
        planner.start_episode(seed, 0)
        fut = planner._futures(state)
        p = sample_plans_v2(planner.model, state.rows, state.piece, state.next_piece, 8, 2,
                            1.0, np.random.default_rng(seed), fut, masked=True)
        got = planner._score_value(state, p, fut)
        for k in range(8):
            if not p.usable[k]:
                assert got[k] == -np.inf
                continue
            want = _ref_value_h2(board, state.piece, state.next_piece,
                                 tuple(int(a) for a in p.actions[k, :2]), vm,
                                 planner.death_penalty)
            assert got[k] == pytest.approx(want, rel=1e-5, abs=1e-5)  # float32 net: batching
            checked += 1
        d = planner.plan(state)  # the played candidate is the best by this value
        assert d.rollout_scores[d.chosen] == np.max(d.rollout_scores)
    assert checked >= 12


def test_value_rerank_with_a_tail_counts_the_tail_points_and_v_at_its_end():
    vm = _value_model()
    H = 4
    planner = PlannerV2(_tiny_v2(H), K=6, H=H, rerank="value", value=vm, futures=2)
    planner.start_episode(1, 0)
    board = random_play_board(3, 10)
    state = PlanState(T.pack_rows(board[None]).astype(np.int32), 2, 5)
    fut = planner._futures(state)
    from difftetris_cli.planning.causal.sampler import sample_plans_v2

    p = sample_plans_v2(planner.model, state.rows, 2, 5, 6, H, 1.0, np.random.default_rng(7),
                        fut, masked=True)
    got = planner._score_value(state, p, fut)
    for k in range(6):
        if not p.usable[k]:
            continue
        per = []
        for m in range(fut.shape[0]):
            seq = [2, 5, *fut[m].tolist()]
            b, pts, dead = to_lists(board), 0, False
            for h in range(H):
                a = int(p.future_actions[k, m, h])
                if a < 0:
                    break
                b, lines, over = place(b, seq[h], a)
                pts += {0: 0, 1: 2, 2: 5, 3: 15, 4: 60}[lines]
                if over or not any(valid_actions(b, seq[h + 1])):
                    dead = True
                    break
            if dead:
                per.append(pts - planner.death_penalty)
            else:
                rows = T.pack_rows(np.array(b, bool)[None])
                per.append(pts + vm.values(rows, [seq[H]], [seq[H + 1]])[0])
        assert got[k] == pytest.approx(np.mean(per), rel=1e-5)


def test_value_rerank_needs_a_value_model():
    with pytest.raises(Exception, match="needs a value model"):
        PlannerV2(_tiny_v2(), K=4, H=2, rerank="value")


# ---------------------------------------------------------------------------- the CLI
def test_eval_refuses_value_without_rerank_value_and_uses_the_shipped_one_by_default(
        tmp_path, capsys):
    db = tmp_path / "r.db"
    code, out, err = run_cli(["eval", "--denoiser", "tetris", "--rerank", "value", "--H", "2",
                              "--episodes", "1", "--max-steps", "3", "--db", db, "--format",
                              "json"], capsys)
    assert code == 0, err  # the shipped value model by default
    from difftetris_cli import weights

    cfg = json.loads(connect(db).execute("SELECT config FROM runs").fetchone()[0])
    assert cfg["value"] == "value"
    assert cfg["value_sha256"] == weights.file_sha256(weights.VALUES["value"])
    code, _, err = run_cli(["eval", "--denoiser", "tetris", "--rerank", "score", "--value",
                            tmp_path / "v.safetensors", "--H", "2", "--episodes", "1",
                            "--max-steps", "3", "--db", db], capsys)
    assert code == 2 and "--value goes with --rerank value" in err
    code, _, err = run_cli(["eval", "--denoiser", "tetris", "--rerank", "value", "--value",
                            tmp_path / "missing.safetensors", "--H", "2", "--episodes", "1",
                            "--max-steps", "3", "--db", db], capsys)
    assert code == 2 and "does not exist" in err and len(err.strip().splitlines()) == 1
    code, _, err = run_cli(["eval", "--denoiser", "v1", "--rerank", "value", "--value",
                            tmp_path / "missing.safetensors", "--episodes", "1",
                            "--max-steps", "3", "--db", db], capsys)
    assert code == 2 and "not supported" in err


def test_configs_without_a_value_hash_as_before():
    d = EvalConfig(rerank="score").hash_dict()
    assert "value" not in d and "value_sha256" not in d
    d = EvalConfig(rerank="value", value="x", value_sha256="ab" * 32).hash_dict()
    assert d["value_sha256"] == "ab" * 32 and "value" not in d


def test_eval_with_a_value_model_records_it_and_replays(tmp_path, capsys):
    vm = _value_model()
    vpath = tmp_path / "v.safetensors"
    save_value(vm.net, vpath, {})
    db = tmp_path / "r.db"
    argv = ["eval", "--denoiser", "tetris", "--rerank", "value", "--value", vpath, "--H", "2",
            "--K", "8", "--episodes", "1", "--max-steps", "6", "--db", db, "--format", "json"]
    code, out, err = run_cli(argv, capsys)
    assert code == 0, err
    import sqlite3

    from difftetris_cli.evaluation.config import eval_command

    conn = sqlite3.connect(db)
    cfg = EvalConfig.from_dict(json.loads(conn.execute("SELECT config FROM runs").fetchone()[0]))
    from difftetris_cli.weights import file_sha256

    assert cfg.value_sha256 == file_sha256(vpath)
    assert f"--value {vpath}" in eval_command(cfg)


def test_value_tail_picks_the_best_of_the_models_top_proposals_by_points_plus_v():
    vm = _value_model(2)
    planner = PlannerV2(_tiny_v2(), K=4, H=4, rerank="value", tail="value", value=vm)
    rng = np.random.default_rng(0)
    boards = [random_play_board(s, 8 + 2 * s) for s in range(6)]
    rows = T.pack_rows(np.stack(boards)).astype(np.int32)
    pieces = rng.integers(7, size=(6, 3))
    feas = T.valid_mask_rows(rows, pieces[:, 0])
    logits = rng.normal(size=(6, 40)).astype(np.float32)
    greedy = np.where(feas, logits, -np.inf).argmax(axis=1)
    got = planner._value_tail(rows, pieces, feas, logits, greedy)
    for i, b in enumerate(boards):
        ids = sorted((a for a in range(40) if feas[i, a]), key=lambda a: (-logits[i, a], a))[:4]
        best, best_v = None, -np.inf
        for a in ids:
            after, lines, over = place(to_lists(b), int(pieces[i, 0]), a)
            pts = {0: 0, 1: 2, 2: 5, 3: 15, 4: 60}[lines]
            if over or not any(valid_actions(after, int(pieces[i, 1]))):
                v = pts - planner.death_penalty
            else:
                r = T.pack_rows(np.array(after, bool)[None])
                v = pts + vm.values(r, [pieces[i, 1]], [pieces[i, 2]])[0]
            if v > best_v + 1e-6:
                best, best_v = a, v
        assert got[i] == best


def test_tail_value_goes_with_rerank_value_only():
    with pytest.raises(Exception, match="value goes with --rerank value"):
        PlannerV2(_tiny_v2(), K=4, H=4, rerank="score", tail="value")


def test_value_rerank_h1_values_the_board_with_the_known_next_piece():
    from difftetris_cli.planning.causal.sampler import sample_plans_v2

    vm = _value_model(3)
    planner = PlannerV2(_tiny_v2(), K=6, H=1, rerank="value", value=vm)
    board = random_play_board(4, 14)
    state = PlanState(T.pack_rows(board[None]).astype(np.int32), 1, 4)
    fut = planner._futures(state)
    p = sample_plans_v2(planner.model, state.rows, 1, 4, 6, 1, 1.0, np.random.default_rng(0),
                        fut, masked=True)
    got = planner._score_value(state, p, fut)
    for k in np.flatnonzero(p.usable):
        after, lines, over = place(to_lists(board), 1, int(p.actions[k, 0]))
        pts = {0: 0, 1: 2, 2: 5, 3: 15, 4: 60}[lines]
        if over or not any(valid_actions(after, 4)):
            want = pts - planner.death_penalty
        else:
            rows = T.pack_rows(np.array(after, bool)[None])
            want = pts + np.mean([vm.values(rows, [4], [n])[0] for n in range(7)])
        assert got[k] == pytest.approx(want, rel=1e-5)


def test_boards_beyond_the_training_range_are_valued_as_its_edge():
    torch.manual_seed(0)
    net = ValueNet(ValueConfig(steps=5, hidden=(8,)))
    feats = torch.from_numpy(value_features(T.pack_rows(_boards(12))))
    net.low.copy_(feats.min(0).values)
    net.high.copy_(feats.max(0).values)
    far = feats[:1] * 10 + 100  # every feature far above anything seen
    edge = feats.max(0).values[None]
    with torch.no_grad():
        assert torch.equal(net(far), net(edge))
