"""The engine's one step of the rules (``play_step``), its rewards and its plan replay
(``PlanReplay``, ``replay_plans``) against the per-cell reference of DESIGN §1-2, §6."""

from __future__ import annotations

import numpy as np
import pytest
import reference as ref

from difftetris_cli.game import engine as T
from difftetris_cli.game.expert import placement_terms
from difftetris_cli.game.training import TrainGames

SHAPED_LINES = {0: 0.0, 1: 2.0, 2: 6.0, 3: 15.0, 4: 40.0}  # DESIGN §6, typed in


# --------------------------------------------------------------------------- inputs
def played_board(rng: np.random.Generator, n_moves: int) -> np.ndarray:
    """A ``(20,)`` row-mask board after ``n_moves`` random feasible placements (fewer if
    the game ends): tall, holed stacks near the top when ``n_moves`` is large."""
    rows = np.zeros((1, T.ROWS), dtype=np.int32)
    for _ in range(n_moves):
        p = np.array([rng.integers(7)])
        feas = np.flatnonzero(T.valid_mask_rows(rows, p)[0])
        if feas.size == 0:
            break
        new, _, over = T.place_rows(rows, p, np.array([rng.choice(feas)]))
        if over[0]:
            break
        rows = new
    return rows[0]


def start_boards(n: int, seed: int) -> np.ndarray:
    """``(n, 20)`` boards: empty, mid-game, nearly topped out, random fill (overhangs,
    holes, filled top rows; no full row, as in a game), a well beside 1-4 full rows, and
    (every sixth) a board where an upright I leaves no room for an O (``blocking_move``)."""
    rng = np.random.default_rng(seed)
    out = np.zeros((n, T.ROWS), dtype=np.int32)
    for i in range(n):
        kind = i % 6
        if kind == 1:
            out[i] = played_board(rng, int(rng.integers(5, 30)))
        elif kind == 2:
            out[i] = played_board(rng, 200)
        elif kind == 3:
            top = int(rng.integers(0, 20))
            cells = rng.random((T.ROWS, T.COLS)) < rng.choice([0.3, 0.6, 0.85])
            cells[:top] = False
            for y in np.flatnonzero(cells.all(axis=1)):
                cells[y, rng.integers(T.COLS)] = False
            out[i] = T.pack_rows(cells[None])[0]
        elif kind == 4:
            depth = int(rng.integers(1, 5))
            out[i, T.ROWS - depth:] = T.FULL_ROW & ~(1 << int(rng.integers(T.COLS)))
        elif kind == 5:  # row 1 filled at the odd columns but c; column c filled below row 4
            c = int(rng.choice([1, 3, 5, 7, 9]))
            out[i, 1] = sum(1 << j for j in (1, 3, 5, 7, 9) if j != c)
            out[i, 5:] = 1 << c
    return out


def blocking_move(rows: np.ndarray, pieces: np.ndarray, actions: np.ndarray,
                  nexts: np.ndarray) -> None:
    """On the boards built as ``start_boards``' kind 5, play an upright I into the gap of
    row 1 and make the next piece an O: row 0 stays empty, yet the O has no place."""
    for i in range(5, len(rows), 6):
        c = next(j for j in (1, 3, 5, 7, 9) if not (rows[i, 1] >> j) & 1)
        pieces[i], actions[i], nexts[i] = 0, 10 + c, 3


def board_of(rows: np.ndarray) -> list[list[bool]]:
    return ref.to_lists(T.unpack_rows(rows[None])[0])


def rows_of(board: list[list[bool]]) -> np.ndarray:
    return T.pack_rows(ref.to_array(board)[None])[0]


def some_actions(rng: np.random.Generator, board: list[list[bool]], piece: int) -> int:
    """Mostly a feasible action, sometimes any of the 40 (often infeasible)."""
    feas = [a for a in range(40) if ref.feasible(board, piece, a)]
    if feas and rng.random() < 0.8:
        return int(rng.choice(feas))
    return int(rng.integers(40))


# --------------------------------------------------------------------------- the reference
def reference_step(board, piece, action, next_piece, steps, max_steps):
    """DESIGN §1 for one board, one cell at a time."""
    if not ref.feasible(board, piece, action):
        return {"feasible": False, "board": board, "lines": 0, "game_over": False,
                "next_mask": ref.valid_actions(board, piece), "steps": steps,
                "termination": "infeasible_action"}
    after, lines, top_out = ref.place(board, piece, action)
    next_mask = ref.valid_actions(after, next_piece)
    game_over = top_out or not any(next_mask)
    steps += 1
    termination = ("game_over" if game_over else "max_steps" if steps >= max_steps else None)
    return {"feasible": True, "board": after, "lines": lines, "game_over": game_over,
            "next_mask": next_mask, "steps": steps, "termination": termination}


def reference_reward(kind, before, after, lines, game_over) -> float:
    if kind == "env":
        return ref.POINTS[lines] + 0.2 - (10.0 if game_over else 0.0)
    h0, he0, b0, _ = ref.features(before)
    h1, he1, b1, _ = ref.features(after)
    board_terms = -2.0 * (h1 - h0) - 0.05 * (he1 - he0) - 0.02 * (b1 - b0)
    if kind == "points":  # the game's points (and §1's other terms), §6's board terms
        return ref.POINTS[lines] + 0.2 - (10.0 if game_over else 0.0) + board_terms
    return SHAPED_LINES[lines] + board_terms - (10.0 if game_over else 0.0)


def reference_replay(board, pieces, actions, gamma, kind):
    """One plan played by the reference: stops at -1, an infeasible action, or the end of
    its game (a top-out, or no feasible action for the next piece where it is given)."""
    out = {"lines": 0, "points": 0, "placements": 0, "dead": False, "usable": True,
           "terms": 0.0, "return": 0.0, "masks": {}, "end": None}
    if not any(ref.valid_actions(board, pieces[0])):
        out["dead"], out["end"] = True, "no first move"
    for h, a in enumerate(actions):
        if out["dead"] or a < 0:
            break
        out["masks"][h] = ref.valid_actions(board, pieces[h])
        if not out["masks"][h][a]:
            out["usable"] = False
            break
        out["terms"] += ref.weighted(ref.eltetris_placement_features(board, pieces[h], a))
        after, lines, top_out = ref.place(board, pieces[h], a)
        over = top_out or (h + 1 < len(pieces)
                           and not any(ref.valid_actions(after, pieces[h + 1])))
        out["return"] += gamma ** h * reference_reward(kind, board, after, lines, over)
        out["lines"] += lines
        out["points"] += ref.POINTS[lines]
        out["placements"] += 1
        out["dead"] = over
        if over:
            out["end"] = "top-out" if top_out else "next piece blocked"
        board = after
    out["board"] = board
    return out


# --------------------------------------------------------------------------- play_step
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_play_step_matches_the_reference(seed):
    rng = np.random.default_rng(seed)
    B, max_steps = 96, 5
    rows = start_boards(B, seed)
    boards = [board_of(r) for r in rows]
    pieces = rng.integers(7, size=B)
    nexts = rng.integers(7, size=B)
    actions = np.array([some_actions(rng, b, int(p)) for b, p in zip(boards, pieces, strict=True)])
    steps = rng.integers(0, max_steps, size=B)
    blocking_move(rows, pieces, actions, nexts)
    s = T.play_step(rows, pieces, actions, nexts, steps=steps, max_steps=max_steps)
    given_mask = T.play_step(rows, pieces, actions, nexts, steps=steps, max_steps=max_steps,
                             mask=T.valid_mask_rows(rows, pieces))
    seen = set()
    for i in range(B):
        want = reference_step(boards[i], int(pieces[i]), int(actions[i]), int(nexts[i]),
                              int(steps[i]), max_steps)
        for got in (s, given_mask):
            assert bool(got.feasible[i]) == want["feasible"]
            assert board_of(got.rows[i]) == want["board"]
            assert int(got.lines[i]) == want["lines"]
            assert int(got.points[i]) == ref.POINTS[want["lines"]]
            assert bool(got.game_over[i]) == want["game_over"]
            assert got.next_mask[i].tolist() == want["next_mask"]
            assert int(got.steps[i]) == want["steps"]
            assert got.termination[i] == want["termination"]
            assert bool(got.truncated[i]) == (want["termination"] == "max_steps")
        seen.add(want["termination"])
        if want["feasible"] and want["game_over"] and not any(want["next_mask"]):
            seen.add("next piece blocked")
    assert {"infeasible_action", "game_over", "max_steps", None, "next piece blocked"} <= seen


def test_play_step_without_a_next_piece_applies_only_the_row0_rule():
    rows = start_boards(64, 7)
    rng = np.random.default_rng(7)
    pieces = rng.integers(7, size=64)
    actions = np.array([some_actions(rng, board_of(r), int(p))
                        for r, p in zip(rows, pieces, strict=True)])
    s = T.play_step(rows, pieces, actions)
    assert s.next_mask is None and s.steps is None and s.truncated is None
    for i in range(64):
        if s.feasible[i]:
            after, lines, top_out = ref.place(board_of(rows[i]), int(pieces[i]), int(actions[i]))
            assert board_of(s.rows[i]) == after and bool(s.game_over[i]) == top_out
        else:
            assert (s.rows[i] == rows[i]).all() and not s.game_over[i]


def test_play_step_place_terms_are_eltetris_placement_terms():
    rows = start_boards(48, 3)
    rng = np.random.default_rng(3)
    pieces = rng.integers(7, size=48)
    actions = np.array([some_actions(rng, board_of(r), int(p))
                        for r, p in zip(rows, pieces, strict=True)])
    s = T.play_step(rows, pieces, actions, place=placement_terms)
    assert (~s.feasible).any() and s.feasible.any()
    for i in range(48):
        want = 0.0
        if s.feasible[i]:
            want = ref.weighted(ref.eltetris_placement_features(board_of(rows[i]),
                                                                int(pieces[i]), int(actions[i])))
        assert s.terms[i] == pytest.approx(want, abs=1e-9)


def test_play_step_does_not_modify_its_inputs():
    rows = start_boards(16, 5)
    mask = T.valid_mask_rows(rows, np.zeros(16, np.int64))
    keep_rows, keep_mask = rows.copy(), mask.copy()
    T.play_step(rows, np.zeros(16, np.int64), np.arange(16) % 40, np.ones(16, np.int64),
                mask=mask, steps=np.zeros(16, np.int64), max_steps=1)
    assert (rows == keep_rows).all() and (mask == keep_mask).all()


# --------------------------------------------------------------------------- rewards
def test_env_reward_is_points_plus_0_2_and_minus_10_on_game_over():
    points = np.array([0, 2, 5, 15, 60, 0, 60])
    over = np.array([False, False, True, False, False, True, True])
    got = T.env_reward(points, over)
    assert got.dtype == np.float64
    # the same float operations as the scalar rule, bit for bit
    assert got.tolist() == [p + 0.2 - (10.0 if o else 0.0) for p, o in zip(points, over,
                                                                             strict=True)]
    assert got[5] == pytest.approx(0.2 - 10.0)


@pytest.mark.parametrize("kind", T.REWARDS)
def test_placement_rewards_match_the_reference(kind):
    rows = start_boards(64, 11)
    rng = np.random.default_rng(11)
    pieces = rng.integers(7, size=64)
    nexts = rng.integers(7, size=64)
    pieces[4::6] = 0  # an I beside each well
    blocking_move(rows, pieces, np.zeros(64, np.int64), nexts)
    feas = T.valid_mask_rows(rows, pieces)
    keep = feas.any(axis=1)
    rows, pieces, nexts, feas = rows[keep], pieces[keep], nexts[keep], feas[keep]
    actions = np.array([rng.choice(np.flatnonzero(f)) for f in feas])
    for i in range(len(rows)):  # every other board: the placement clearing the most lines
        if i % 2:
            cand = np.flatnonzero(feas[i])
            lines = T.place_rows(np.repeat(rows[i:i + 1], cand.size, 0),
                                 np.full(cand.size, pieces[i]), cand)[1]
            actions[i] = cand[np.argmax(lines)]
    s = T.play_step(rows, pieces, actions, nexts)
    got = T.placement_reward(kind, rows, s.rows, s.lines, s.game_over)
    want = [reference_reward(kind, board_of(rows[i]), board_of(s.rows[i]), int(s.lines[i]),
                             bool(s.game_over[i])) for i in range(len(rows))]
    np.testing.assert_allclose(got, want, rtol=0, atol=1e-9)
    assert s.game_over.any() and (s.lines > 0).any()


def test_unknown_reward_is_an_error():
    z = np.zeros((1, T.ROWS), np.int32)
    with pytest.raises(ValueError, match="unknown reward"):
        T.placement_reward("lines", z, z, np.zeros(1, np.int64), np.zeros(1, bool))
    with pytest.raises(ValueError, match="unknown reward"):
        T.PlanReplay(z, np.zeros(2, np.int64), reward="lines")


# --------------------------------------------------------------------------- plan replay
def plan_inputs(seed: int, N: int = 80, H: int = 6):
    """N plans from a few start boards: mostly feasible actions (chosen on the reference's
    own boards), some infeasible ones, some early stops (-1)."""
    rng = np.random.default_rng(seed)
    rows = start_boards(N, seed)
    pieces = rng.integers(7, size=(N, H + 1))
    actions = np.full((N, H), -1, dtype=np.int64)
    first, nexts = actions[:, 0].copy(), pieces[:, 1].copy()
    blocking_move(rows, pieces[:, 0], first, nexts)
    pieces[:, 1] = nexts
    for i in range(N):
        board = board_of(rows[i])
        stop = int(rng.integers(1, H + 1)) if rng.random() < 0.25 else H
        if i % 6 == 5:
            actions[i, 0] = first[i]
            continue
        for h in range(stop):
            a = some_actions(rng, board, int(pieces[i, h])) if rng.random() < 0.97 else 0
            actions[i, h] = a
            if not ref.feasible(board, int(pieces[i, h]), a):
                break
            board, _, top_out = ref.place(board, int(pieces[i, h]), a)
            if top_out:
                break
    return rows, pieces, actions


@pytest.mark.parametrize("seed,kind", [(0, "shaped"), (1, "env"), (2, "shaped")])
def test_replay_plans_matches_a_loop_over_the_reference(seed, kind):
    rows, pieces, actions = plan_inputs(seed)
    N, H = actions.shape
    masks = np.ones((N, H, T.N_ACTIONS), dtype=bool)
    rep = T.replay_plans(rows, actions, pieces, place=placement_terms, reward=kind, gamma=0.9,
                         masks=masks)
    counts = {"top-out": 0, "next piece blocked": 0, "unusable": 0, "stopped early": 0}
    for i in range(N):
        want = reference_replay(board_of(rows[i]), pieces[i].tolist(), actions[i].tolist(),
                                0.9, kind)
        assert board_of(rep.rows[i]) == want["board"]
        assert int(rep.lines[i]) == want["lines"]
        assert int(rep.points[i]) == want["points"]
        assert int(rep.placements[i]) == want["placements"]
        assert bool(rep.dead[i]) == want["dead"]
        assert bool(rep.usable[i]) == want["usable"]
        assert int(rep.death_step[i]) == (want["placements"] if want["dead"] else -1)
        assert rep.terms[i] == pytest.approx(want["terms"], abs=1e-9)
        assert rep.discounted_return[i] == pytest.approx(want["return"], abs=1e-9)
        for h in range(H):
            assert masks[i, h].tolist() == want["masks"].get(h, [True] * 40)
        if want["end"] in counts:
            counts[want["end"]] += 1
        counts["unusable"] += not want["usable"]
        counts["stopped early"] += want["usable"] and not want["dead"] and (actions[i] < 0).any()
    assert all(counts.values()), counts


def test_replay_of_one_board_with_shared_pieces_equals_the_per_row_replay():
    rows, pieces, actions = plan_inputs(4, N=40, H=5)
    one = rows[5:6]
    shared = pieces[0]
    a = T.replay_plans(one, actions, shared)
    b = T.replay_plans(np.repeat(one, 40, axis=0), actions, np.repeat(shared[None], 40, axis=0))
    for name in ("rows", "lines", "points", "placements", "dead", "usable", "mask"):
        np.testing.assert_array_equal(getattr(a, name), getattr(b, name))
    assert a.terms is None and a.discounted_return is None


def test_the_start_mask_and_a_blocked_first_piece():
    """A row whose first piece has no feasible action is dead before any placement."""
    full_top = np.zeros((2, T.ROWS), np.int32)
    full_top[1, 0] = T.FULL_ROW & ~1  # row 0 all filled but column 0: only a vertical I fits
    rep = T.PlanReplay(full_top, np.array([[3, 0], [3, 0]]))  # an O first
    assert rep.mask[0].tolist() == ref.valid_actions(board_of(full_top[0]), 3)
    assert not rep.dead[0] and rep.dead[1] and rep.live().tolist() == [0]
    assert rep.death_step.tolist() == [-1, 0]


def test_stepping_a_plan_replay_equals_replaying_its_actions():
    """A sampler's loop (mask, choose, play) and ``replay_plans`` of the chosen actions agree;
    the masks a sampler sees are the reference's for each row's own board."""
    rows = start_boards(32, 9)
    rng = np.random.default_rng(9)
    pieces = rng.integers(7, size=(32, 7))
    rep = T.PlanReplay(rows, pieces)
    actions = np.full((32, 6), -1, dtype=np.int64)
    boards = [board_of(r) for r in rows]
    for h in range(6):
        live = rep.live()
        if live.size == 0:
            break
        for i in live:
            assert rep.mask[i].tolist() == ref.valid_actions(boards[i], int(pieces[i, h]))
        a = np.array([rng.choice(np.flatnonzero(rep.mask[i])) for i in live])
        assert rep.play(live, a).all()
        actions[live, h] = a
        for i, ai in zip(live, a, strict=True):
            boards[i] = ref.place(boards[i], int(pieces[i, h]), int(ai))[0]
    again = T.replay_plans(rows, actions, pieces)
    for name in ("rows", "lines", "placements", "dead", "usable"):
        np.testing.assert_array_equal(getattr(rep, name), getattr(again, name))
    assert rep.dead.any() and (~rep.dead).any()


def test_play_past_the_pieces_is_an_error():
    rep = T.PlanReplay(np.zeros((1, T.ROWS), np.int32), np.array([0]))
    rep.play(np.array([0]), np.array([0]))
    with pytest.raises(ValueError, match="no piece for position 1"):
        rep.play(np.array([0]), np.array([0]))


# --------------------------------------------------------------------------- the games on it
def test_train_games_refuse_an_infeasible_action():
    games = TrainGames(2, seed=0, max_steps=10)
    bad = np.array([int(np.flatnonzero(~m)[0]) if (~m).any() else 0 for m in games.mask])
    with pytest.raises(ValueError, match="infeasible action"):
        games.step(bad)


def test_train_games_follow_tetris_game_over_several_episodes():
    """One training game and TetrisGame on the same pieces: rewards, game over, truncation
    at the cap, restarts (episode i of the training seed is the i-th game started)."""
    games = TrainGames(1, seed=5, max_steps=12, reward="env")
    rng = np.random.default_rng(0)
    ends = []
    for episode in range(6):
        game = T.TetrisGame(5 + 1_000_000, episode, max_steps=12)
        while not game.done:
            mask = games.valid_mask()
            assert (mask[0] == game.valid_actions()).all()
            a = int(rng.choice(np.flatnonzero(mask[0])))
            out = games.step(np.array([a]))
            res = game.step(a)
            assert out["reward"][0] == np.float32(res.reward)
            assert bool(out["terminal"][0]) == (res.termination == "game_over")
            if res.done:
                assert out["finished"] == [(game.score, game.steps)]
                assert not out["next_mask"][0].any() or res.termination == "max_steps"
            else:
                assert out["finished"] == [] and (out["next_rows"][0] == game.rows[0]).all()
        ends.append(game.termination)
    assert "max_steps" in ends
