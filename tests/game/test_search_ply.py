"""``score.expectimax_values`` at depth > 1 (``--tail search``) against a slow, obvious
reference: every piece sequence enumerated one placement at a time with the engine, every
plan valued by ``plan_values`` (the teacher's evaluation of a plan of any length), the
``width`` best placements of each unknown piece but the last searched on, the best of the
last one's, and the mean over the 7 pieces at each unknown position."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from difftetris_cli.game import engine as T
from difftetris_cli.game import expert as X
from difftetris_cli.game.score import _params_arrays, expectimax_values, plan_values
from difftetris_cli.game.states import realistic_states

from .test_score import two_piece_plans

PENALTY = 100.0


def surface_params(high: bool = False) -> X.TetrisParams:
    p = X.use_tetris_weights(X.tetris_weights_file("surface"))
    X.use_tetris_weights(None)
    return replace(p, high_stack=0) if high else p


def _continue(rows, acts, pieces, piece, params):
    """Every feasible placement of ``piece`` after the plan ``acts``: ``(actions, plan
    values, dead)`` in the mask's order (empty: none is feasible)."""
    board = rows.copy()
    for a, p in zip(acts, pieces, strict=True):
        board = T.place_rows(board, np.array([p]), np.array([a]))[0]
    feasible = np.flatnonzero(T.valid_mask_rows(board, np.array([piece]))[0])
    if feasible.size == 0:
        return feasible, np.zeros(0), np.zeros(0, bool)
    over = T.place_rows(np.repeat(board, feasible.size, axis=0),
                        np.full(feasible.size, piece), feasible)[2]
    plans = np.array([[*acts, a] for a in feasible])
    v = plan_values(rows, plans, np.array([*pieces, piece]), over, PENALTY, params)
    return feasible, v, over


def reference(rows, acts, pieces, own, depth, width, params, futures=None):
    """The value of the alive plan ``acts`` (worth ``own``) over ``depth`` unknown pieces.
    With ``futures``, the last piece's best placement (ties to the lower action) is charged
    the death cost times the share of ``futures`` in which it dies played on (``dies_on``)."""
    death = params.death + PENALTY
    out = []
    for piece in range(T.N_PIECES):
        feasible, v, over = _continue(rows, acts, pieces, piece, params)
        if feasible.size == 0:
            out.append(own - death)
            continue
        if depth == 1 and futures is None:
            out.append(v.max())
            continue
        if depth == 1:
            k = min(range(feasible.size), key=lambda k: (-v[k], k))
            share = 0.0 if over[k] else np.mean([
                dies_on(rows, [*acts, feasible[k]], [*pieces, piece], future, params)
                for future in futures])
            out.append(v[k] - death * share)
            continue
        order = sorted(range(feasible.size), key=lambda j: (-v[j], j))[:width]
        best = -np.inf
        for j in order:
            e = v[j] if over[j] else reference(rows, [*acts, feasible[j]], [*pieces, piece],
                                               v[j], depth - 1, width, params, futures)
            best = max(best, e)
        out.append(best)
    return float(np.mean(out))


STATES = realistic_states(6, seed=11)


@pytest.mark.parametrize("i", range(len(STATES)))
@pytest.mark.parametrize(("depth", "width", "high"), [(2, 2, False), (2, 3, False),
                                                       (2, 2, True)])
def test_the_search_is_the_enumerated_expectation(i, depth, width, high):
    rows, piece, nxt = STATES[i]
    params = surface_params(high)
    prefix, dead = two_piece_plans(rows, piece, nxt)
    top = 3
    got = expectimax_values(rows, prefix, np.array([piece, nxt]), dead, PENALTY, top, params,
                            depth=depth, width=width)
    two = plan_values(rows, prefix, np.array([piece, nxt]), dead, PENALTY, params)
    kept = np.argsort(-two, kind="stable")[:top]
    kept = kept[~dead[kept]]
    assert kept.size
    for k in kept:
        want = reference(rows, list(prefix[k]), [piece, nxt], two[k], depth, width, params)
        assert got[k] == pytest.approx(want, rel=1e-12, abs=1e-9)
    # the other prefixes rank below every searched one, in their two-placement order
    rest = np.setdiff1d(np.flatnonzero(np.isfinite(two)), kept)
    assert (got[rest] < got[kept].min()).all()
    assert (np.argsort(-got[rest], kind="stable") == np.argsort(-two[rest], kind="stable")).all()


def test_depth_one_is_the_teachers_ply_whatever_the_width():
    rows, piece, nxt = STATES[0]
    params = surface_params()
    prefix, dead = two_piece_plans(rows, piece, nxt)
    one = expectimax_values(rows, prefix, np.array([piece, nxt]), dead, PENALTY, 16, params)
    for width in (1, 5):
        again = expectimax_values(rows, prefix, np.array([piece, nxt]), dead, PENALTY, 16,
                                  params, depth=1, width=width)
        assert one.tobytes() == again.tobytes()


def test_a_wider_search_is_never_worth_less():
    """Searching more placements of the third piece can only find a better continuation."""
    rows, piece, nxt = STATES[2]
    params = surface_params()
    prefix, dead = two_piece_plans(rows, piece, nxt)
    args = (rows, prefix, np.array([piece, nxt]), dead, PENALTY, 4, params)
    narrow = expectimax_values(*args, depth=2, width=1)
    wide = expectimax_values(*args, depth=2, width=4)
    two = plan_values(rows, prefix, np.array([piece, nxt]), dead, PENALTY, params)
    kept = np.argsort(-two, kind="stable")[:4]
    kept = kept[~dead[kept]]
    assert (wide[kept] >= narrow[kept] - 1e-9).all() and (wide[kept] > narrow[kept]).any()


def top_per_group(groups: np.ndarray, values: np.ndarray, width: int) -> np.ndarray:
    """Indices of the ``width`` highest ``values`` of each group (``groups`` ascending),
    ties in index order; grouped, best first (numpy: the reference of ``children_top``)."""
    order = np.lexsort((-values, groups))
    g = groups[order]
    start = np.searchsorted(g, g, side="left")
    return order[np.arange(order.size) - start < width]


def test_the_reference_pick_takes_the_best_of_each_group_ties_in_order():
    groups = np.array([0, 0, 0, 1, 1, 3, 3, 3])
    values = np.array([1.0, 5.0, 5.0, 2.0, 7.0, 0.0, -1.0, 3.0])
    assert top_per_group(groups, values, 2).tolist() == [1, 2, 4, 3, 7, 5]
    assert top_per_group(groups, values, 1).tolist() == [1, 4, 7]


@pytest.mark.parametrize("width", [1, 2, 3])
@pytest.mark.parametrize("high", [False, True])
def test_children_top_is_every_child_valued_then_the_best_picked(width, high):
    """``_Plans.children_top`` (compiled, building the kept children only) against every
    child built (``children``), valued in numpy (``values``) and picked by the reference:
    the same parents, actions' boards, sums and values, bit for bit."""
    params = surface_params(high)
    ties = 0
    for rows, c, n in STATES:
        acts, _ = two_piece_plans(rows, c, n)
        plans = X._Plans(np.zeros(len(acts), dtype=np.int64), acts[:, 0],
                         np.repeat(rows, len(acts), axis=0), np.zeros(len(acts)),
                         np.zeros(len(acts)), np.zeros(len(acts)),
                         np.zeros(len(acts), dtype=bool), np.zeros(len(acts), dtype=bool))
        plans = plans.extend(np.arange(len(acts)), np.full(len(acts), c), acts[:, 0])
        plans.over = np.zeros(len(acts), dtype=bool)
        each = np.repeat(np.arange(min(len(acts), 12)), T.N_PIECES)
        parents = plans.take(each)
        piece = np.tile(np.arange(T.N_PIECES), each.size // T.N_PIECES)
        weights, low, death, surface = _params_arrays(rows, params, PENALTY)
        parent, child = parents.children(piece)
        v = child.values(weights, low, params.well_column, death, surface)
        sel = top_per_group(parent, v, width)
        want = child.take(sel)
        got_parent, got, got_v = parents.children_top(piece, width, weights, low,
                                                      params.well_column, death, surface)
        np.testing.assert_array_equal(got_parent, parent[sel])
        assert got_v.tobytes() == v[sel].tobytes()
        for name in ("root", "first", "rows", "landing", "eroded", "points", "small", "over"):
            a, b = getattr(got, name), getattr(want, name)
            assert a.dtype == b.dtype and a.tobytes() == b.tobytes(), name
        ties += int(sum(len(g) - len(np.unique(g)) for g in np.split(v, np.unique(parent,
                                                                     return_index=True)[1][1:])))
    assert ties > 0  # equal values occur, so the tie rule is exercised


def dies_on(rows, acts, pieces, future, params):
    """Whether the game of the alive plan ``acts`` ends when it is played on over the known
    pieces ``future``, each placed where the longer plan's value is best (ties to the lower
    action): a placement that tops out, or a piece with no feasible placement."""
    for piece in future:
        feasible, v, over = _continue(rows, acts, pieces, piece, params)
        if feasible.size == 0:
            return True
        j = min(range(feasible.size), key=lambda j: (-v[j], j))
        if over[j]:
            return True
        acts, pieces = [*acts, feasible[j]], [*pieces, int(piece)]
    return False


# 17 rows of 8 cells and an open well: imagined games end on the way, and some pieces find
# no place (both of the survival check's death rules are reached)
TALL = (np.array([[0, 0, 0, 479, 495, 447, 447, 495, 383, 479, 479, 495, 479, 479, 255, 507,
                   503, 495, 503, 447]], dtype=np.int32), 5, 1)


@pytest.mark.parametrize(("i", "futures", "high"), [
    (0, [[3, 0, 1, 2]], False), (3, [[1, 4], [5, 1], [2, 2]], False), (4, [[0, 5]], True),
    (None, [[0, 6], [3, 5]], False), (None, [[2, 2, 2, 2], [6, 5, 4, 3]], True)])
def test_the_survival_check_is_the_search_less_the_deaths_of_each_future(i, futures, high):
    """``expectimax_values(depth=2, sampled=F)`` (``--tail search`` past
    ``SEARCH_EXACT_H``): the two-piece search, every plan it values played on over every
    future of F and charged the death cost times the share of them that die."""
    rows, piece, nxt = TALL if i is None else STATES[i]
    params = surface_params(high)
    prefix, dead = two_piece_plans(rows, piece, nxt)
    top = 2
    futures = np.array(futures)
    args = (rows, prefix, np.array([piece, nxt]), dead, PENALTY, top, params)
    got = expectimax_values(*args, depth=2, width=2, sampled=futures)
    plain = expectimax_values(*args, depth=2, width=2)
    two = plan_values(rows, prefix, np.array([piece, nxt]), dead, PENALTY, params)
    kept = np.argsort(-two, kind="stable")[:top]
    kept = kept[~dead[kept]]
    assert kept.size
    for k in kept:
        want = reference(rows, list(prefix[k]), [piece, nxt], two[k], 2, 2, params, futures)
        assert got[k] == pytest.approx(want, rel=1e-12, abs=1e-9)
        # no death in any future: the search's own value, bit for bit
        if want == pytest.approx(reference(rows, list(prefix[k]), [piece, nxt], two[k], 2, 2,
                                           params), rel=1e-12, abs=1e-9):
            assert got[k].tobytes() == plain[k].tobytes()
    if i is None:  # the tall board's futures do end games: the check charges them
        assert (got[kept] < plain[kept]).any()
    rest = np.setdiff1d(np.flatnonzero(np.isfinite(two)), kept)
    assert (got[rest] < got[kept].min()).all()


def test_the_sampled_futures_must_be_a_table_of_pieces():
    rows, piece, nxt = STATES[0]
    prefix, dead = two_piece_plans(rows, piece, nxt)
    for futures in (np.zeros((1, 0), int), np.zeros((0, 2), int), np.zeros(2, int)):
        with pytest.raises(ValueError, match="sampled futures"):
            expectimax_values(rows, prefix, np.array([piece, nxt]), dead, PENALTY, 2,
                              surface_params(), depth=2, sampled=futures)
