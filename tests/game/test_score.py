"""``score.plan_values``: the teacher's ``tetris`` evaluation of whole plans. For plans of
two placements it must give exactly the teacher's two-piece values (the best plan of each
first action is the teacher's score of that action); longer plans sum their placements'
terms as the teacher does over two."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from difftetris_cli.game import engine as T
from difftetris_cli.game import expert as X
from difftetris_cli.game.score import plan_values
from difftetris_cli.game.states import realistic_states


def two_piece_plans(rows, piece, nxt):
    """Every (a1, a2) plan, its death flag, and single-placement plans that end the game."""
    out, dead = [], []
    for a1 in np.flatnonzero(T.valid_mask_rows(rows, np.array([piece]))[0]):
        after, _, over = T.place_rows(rows, np.array([piece]), np.array([a1]))
        second = np.flatnonzero(T.valid_mask_rows(after, np.array([nxt]))[0])
        if over[0] or second.size == 0:
            out.append([a1, -1])
            dead.append(True)
            continue
        for a2 in second:
            _, _, over2 = T.place_rows(after, np.array([nxt]), np.array([a2]))
            out.append([a1, a2])
            dead.append(bool(over2[0]))
    return np.array(out), np.array(dead)


def well_ready() -> tuple[np.ndarray, int, int]:
    """Four rows full but for the well column, an I piece to play and an O after it: the
    tetris (vertical I in the well) is on the table, and so are 1-3-line clears."""
    board = np.zeros((T.ROWS, T.COLS), dtype=bool)
    board[-4:, :-1] = True
    board[-5, :3] = True
    return T.pack_rows(board[None]), 0, 3


STATES = [*realistic_states(12, seed=4), well_ready()]


@pytest.mark.parametrize("i", range(len(STATES)))
@pytest.mark.parametrize("high", [False, True])
def test_two_placement_plans_give_the_teachers_scores(i, high):
    rows, piece, nxt = STATES[i]
    params = X.tetris_params()
    if high:  # El-Tetris mode from the first row of stack
        params = replace(params, high_stack=0)
    plans, dead = two_piece_plans(rows, piece, nxt)
    values = plan_values(rows, plans, np.array([piece, nxt]), dead, 100.0, params)
    best = np.full(T.N_ACTIONS, -np.inf)
    np.maximum.at(best, plans[:, 0], values)
    teacher = X.tetris_scores_batch(
        rows, np.array([piece]), np.array([nxt]), np.array([params.weights]),
        np.array([params.high_stack]), np.array([params.death + 100.0]),
        well_column=params.well_column, expectimax_plans=0)[0]
    np.testing.assert_allclose(best, teacher, rtol=1e-12, atol=1e-9)


def test_a_tetris_is_not_a_small_clear():
    rows, piece, nxt = well_ready()
    params = replace(X.tetris_params(), high_stack=T.ROWS + 1)
    tetris = np.array([[1 * 10 + 9]])  # the vertical I at x = 9
    single = np.array([[0 * 10 + 6]])  # a flat I on the fifth row: no line
    v = plan_values(rows, np.concatenate([tetris, single]), np.array([piece]),
                    np.zeros(2, bool), 0.0, params)
    w = dict(zip(X.TETRIS_TERMS, params.weights, strict=True))
    after, lines, _, lh, er = X.placement_parts(rows, np.array([piece]), tetris[0])
    assert lines[0] == 4
    b = X.tetris_board_features(after, params.well_column)[0]
    expected = (w["landing_height"] * lh[0] + w["eroded_cells"] * er[0] + w["points"] * 60
                + np.dot([w[k] for k in ("row_transitions", "col_transitions", "holes",
                                         "wells", "well_cells", "max_height")],
                         b[[0, 1, 2, 3, 4, 5]]))
    assert v[0] == pytest.approx(expected, rel=1e-12)


def test_a_longer_plan_sums_each_placements_terms():
    rows, piece, nxt = STATES[3]
    params = replace(X.tetris_params(), high_stack=T.ROWS + 1)
    rng = np.random.default_rng(0)
    pieces = np.array([piece, nxt, 2, 5, 0, 6])
    cur, acts = rows.copy(), []
    landing = eroded = points = 0.0
    small = False
    for p in pieces:
        a = int(rng.choice(np.flatnonzero(T.valid_mask_rows(cur, np.array([p]))[0])))
        after, lines, _, lh, er = X.placement_parts(cur, np.array([p]), np.array([a]))
        landing, eroded = landing + lh[0], eroded + er[0]
        points += T.POINTS[lines[0]]
        small |= 0 < lines[0] < 4
        cur = after
        acts.append(a)
    b = X.tetris_board_features(cur, params.well_column)[0]
    w = dict(zip(X.TETRIS_TERMS, params.weights, strict=True))
    by_hand = (w["landing_height"] * landing + w["eroded_cells"] * eroded
               + w["row_transitions"] * b[0] + w["col_transitions"] * b[1]
               + w["holes"] * b[2] + w["wells"] * b[3] + w["points"] * points
               + w["well_cells"] * b[4] + w["small_clear"] * small + w["max_height"] * b[5])
    got = plan_values(rows, np.array([acts, acts[:3] + [-1, -1, -1]]), pieces,
                      np.array([False, True]), 50.0, params)
    assert got[0] == pytest.approx(by_hand, rel=1e-12)
    assert got[1] < -params.death  # the shorter plan died: it pays the death cost


@pytest.mark.parametrize("i", range(len(STATES)))
def test_the_expectimax_ply_over_all_plans_gives_the_teachers_scores(i):
    """Given every two-placement plan as a prefix, the expectimax over the third piece of
    the best 16 equals the teacher's expectimax scores of their first actions, and the
    best first action is the teacher's."""
    from difftetris_cli.game.score import expectimax_values

    rows, piece, nxt = STATES[i]
    params = replace(X.tetris_params(), expectimax_plans=16)
    plans, dead = two_piece_plans(rows, piece, nxt)
    values = expectimax_values(rows, plans, np.array([piece, nxt]), dead, 100.0, 16, params)
    mine = np.full(T.N_ACTIONS, -np.inf)
    np.maximum.at(mine, plans[:, 0], values)
    teacher = X.tetris_scores(rows, piece, nxt, 100.0, params)
    two = plan_values(rows, plans, np.array([piece, nxt]), dead, 100.0, params)
    kept = np.argsort(-two, kind="stable")[:16]
    kept_first = np.unique(plans[kept[~dead[kept]], 0])
    np.testing.assert_allclose(mine[kept_first], teacher[kept_first], rtol=1e-12, atol=1e-9)
    assert int(np.argmax(mine)) == int(np.argmax(teacher))


def _replayed_step_by_step(rows, actions, pieces):
    """The reference of ``score._replayed`` (its numpy form before ``kernels.replay``): the
    plans extended one step at a time by ``expert._Plans``' own ``take`` and ``extend``."""
    actions = np.asarray(actions, dtype=np.int64)
    n, length = actions.shape
    pieces = np.broadcast_to(np.asarray(pieces, dtype=np.int64), (n, length))
    root = np.asarray(rows, dtype=np.int32).reshape(1, T.ROWS)
    plans = X._Plans(np.zeros(n, dtype=np.int64), actions[:, 0], np.repeat(root, n, axis=0),
                     np.zeros(n), np.zeros(n), np.zeros(n), np.zeros(n, dtype=bool),
                     np.zeros(n, dtype=bool))
    for h in range(length):
        idx = np.flatnonzero(actions[:, h] >= 0)
        if idx.size == 0:
            break
        step = plans.take(idx).extend(np.arange(idx.size), pieces[idx, h], actions[idx, h])
        for name in ("rows", "landing", "eroded", "points", "small", "over"):
            getattr(plans, name)[idx] = getattr(step, name)
    return plans


@pytest.mark.parametrize("i", range(len(STATES)))
def test_the_compiled_replay_is_the_step_by_step_one(i):
    """``score._replayed`` (one ``kernels.replay`` call) against the plans extended step by
    step: the same boards, sums and flags, bit for bit. Random feasible plans of 6 steps,
    some ending early (-1 from there), some skipping a step, a step that no plan plays
    (the replay stops there, later actions unplayed), games ended on the way."""
    from difftetris_cli.game.score import _replayed

    rows, _, _ = STATES[i]
    rng = np.random.default_rng(i)
    n, length = 48, 6
    pieces = rng.integers(0, T.N_PIECES, (n, length))
    actions = np.full((n, length), -1, dtype=np.int64)
    for p in range(n):
        board = rows.copy()
        for h in range(length):
            if h == 4 or rng.random() < 0.1:  # no plan plays step 4
                continue
            feasible = np.flatnonzero(T.valid_mask_rows(board, pieces[p, h:h + 1])[0])
            if feasible.size == 0 or rng.random() < 0.05:
                break
            actions[p, h] = rng.choice(feasible)
            board, _, over = T.place_rows(board, pieces[p, h:h + 1], actions[p, h:h + 1])
            if over[0]:
                break
    got = _replayed(rows, actions, pieces)
    want = _replayed_step_by_step(rows, actions, pieces)
    for name in ("root", "first", "rows", "landing", "eroded", "points", "small", "over"):
        g, w = getattr(got, name), getattr(want, name)
        assert g.dtype == w.dtype and g.tobytes() == w.tobytes(), name
    played = (actions[:, :4] >= 0).sum(axis=1)
    assert (played >= 3).any() and (played < 3).any()
    assert (actions[:, 5] >= 0).any()  # played only if the replay did not stop at step 4
    assert not np.array_equal(want.rows, np.repeat(rows.reshape(1, -1), n, axis=0))
