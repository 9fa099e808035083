"""The ``tetris`` evaluation of whole plans: the score-seeking teacher's board evaluation
(``expert.tetris_params``) applied to plans of any length, batched.

A plan of placements from the current board is worth what the teacher's two-piece search
would give it, extended to its length: while the stack (outside the well column) is low
at the root, the weighted sum of the placements' landing heights, eroded cells and points,
an indicator that any placement cleared 1-3 lines, and the board features of the plan's
last board (row and column transitions, holes and wells with the well counted as filled,
cells in the well, the tallest column outside it); once the stack is high, El-Tetris
alone. A plan whose imagined game ends pays the teacher's death cost plus the caller's
death penalty. For a two-placement plan this is exactly the teacher's value of it.
"""

from __future__ import annotations

import numpy as np

from . import engine as T
from . import kernels as K
from .expert import TetrisParams, _Plans, tetris_params


def _replayed(rows: np.ndarray, actions: np.ndarray, pieces: np.ndarray) -> _Plans:
    """The teacher's plan records (``expert._Plans``: last board and per-placement sums) of
    N plans played from one board; a plan stops at its first -1 action."""
    actions = np.ascontiguousarray(actions, dtype=np.int64)
    n, length = actions.shape
    pieces = np.ascontiguousarray(
        np.broadcast_to(np.asarray(pieces, dtype=np.int64), (n, length)))
    root = np.asarray(rows, dtype=np.int32).reshape(T.ROWS)
    # one compiled pass (``kernels.replay``): ``_Plans.extend`` step by step, in its order
    return _Plans(np.zeros(n, dtype=np.int64), actions[:, 0], *K.replay(root, actions, pieces))


def _params_arrays(rows: np.ndarray, p: TetrisParams, death_penalty: float):
    """``_Plans.values``' per-root arguments for the one root board ``rows``."""
    weights, low, surface = p.root_arrays(np.asarray(rows, dtype=np.int32).reshape(1, T.ROWS))
    return weights, low, np.array([p.death + death_penalty]), surface


def plan_values(rows: np.ndarray, actions: np.ndarray, pieces: np.ndarray, dead: np.ndarray,
                death_penalty: float, params: TetrisParams | None = None) -> np.ndarray:
    """The ``tetris`` evaluation of N plans from one board, ``(N,)`` float64.

    ``rows (1, 20)``: the board the plans start on; ``actions (N, L)``: each plan's action
    ids, -1 after its end (a plan stops at its death or an infeasible action, as the
    samplers pad it); ``pieces (N, L)`` or ``(L,)``: the piece each position places;
    ``dead (N,)``: the plan's imagined game ended (it pays ``params.death`` plus
    ``death_penalty``). Every non-negative action must be feasible where it is played.
    The value is the teacher's own (``expert._Plans.values``) of the replayed plan.
    """
    p = tetris_params() if params is None else params
    plans = _replayed(rows, actions, pieces)
    plans.over = np.asarray(dead, dtype=bool)
    weights, low, death, surface = _params_arrays(rows, p, death_penalty)
    return plans.values(weights, low, p.well_column, death, surface)


def _ply(plans: _Plans, depth: int, width: int, fallback: np.ndarray, weights, low,
         well_column: int, death: np.ndarray, surface,
         sampled: np.ndarray | None = None) -> np.ndarray:
    """Each plan's value in expectation over the 7 pieces that may come next, ``(n,)``: the
    mean over the pieces of the best placement's value. ``depth`` 1: the best by the
    evaluation of the plan one placement longer (the teacher's ply); ``depth`` d > 1: each
    piece's ``width`` best placements by that evaluation are each valued ``_ply(d - 1)``
    and the best of those counts. A piece with no feasible placement costs the death:
    ``fallback`` (the plan's own value) minus the death cost.

    ``sampled (M, S)``: the last unknown piece's best placement is also played on over the
    S pieces of each of the M futures (``_tail_deaths``), and it is charged the death cost
    times the share of the futures in which that continuation's game ends. Without a
    death the value is the one without ``sampled``, bit for bit.
    """
    n = plans.root.size
    each = np.repeat(np.arange(n), T.N_PIECES)
    piece = np.tile(np.arange(T.N_PIECES), n)
    parents = plans.take(each)
    if depth == 1 and sampled is None:
        best = parents.children_best(piece, weights, low, well_column, death, surface)
    else:
        # each piece's ``width`` best placements by the evaluation, ties to the lower
        # action, from the compiled scan that builds only those (``kernels.children_top``);
        # the last piece's best, as ``children_best`` values it, where futures play it on
        parent, sub, v = parents.children_top(piece, width if depth > 1 else 1, weights, low,
                                              well_column, death, surface)
        e = v.copy()
        alive = np.flatnonzero(~sub.over)  # a placement that ends the game: its own value
        if alive.size:
            on, args = sub.take(alive), (weights, low, well_column, death, surface)
            if depth > 1:
                e[alive] = _ply(on, depth - 1, width, v[alive], *args, sampled=sampled)
            else:
                died = _tail_deaths(on, sampled, *args)
                hit = died > 0  # only there: the value stays the same bits elsewhere
                e[alive[hit]] = v[alive[hit]] - death[on.root[hit]] * died[hit]
        best = np.full(each.size, -np.inf)
        np.maximum.at(best, parent, e)
    blocked = ~np.isfinite(best)
    best[blocked] = fallback[each[blocked]] - death[plans.root[each[blocked]]]
    return best.reshape(n, T.N_PIECES).mean(axis=1)


def _tail_deaths(plans: _Plans, sampled: np.ndarray, weights, low, well_column: int,
                 death: np.ndarray, surface) -> np.ndarray:
    """The share of the M futures in which each plan's game ends when it is played on over
    the future's S pieces, ``(n,)``: under future m (``sampled[m]``, the same for every plan:
    common random numbers) each piece is placed where the evaluation of the plan one
    placement longer is best (ties to the lower action); the game ends where a placement
    tops out or a piece has no feasible placement."""
    n = plans.root.size
    m, s = sampled.shape
    cur = plans.take(np.repeat(np.arange(n), m))
    pieces = np.tile(np.asarray(sampled, dtype=np.int64), (n, 1))
    dead = np.ones(n * m, dtype=bool)
    at = np.arange(n * m)  # the slot of ``dead`` each plan of ``cur`` is
    for j in range(s):
        parent, sub, _ = cur.children_top(pieces[at, j], 1, weights, low, well_column, death,
                                          surface)
        go = np.flatnonzero(~sub.over)
        at, cur = at[parent[go]], sub.take(go)
        if at.size == 0:
            break
    dead[at] = False
    return dead.reshape(n, m).mean(axis=1)


def expectimax_values(rows: np.ndarray, prefix: np.ndarray, pieces: np.ndarray,
                      dead: np.ndarray, death_penalty: float, top: int,
                      params: TetrisParams | None = None, depth: int = 1,
                      width: int = 2, sampled: np.ndarray | None = None) -> np.ndarray:
    """The teacher's expectimax ply over the unknown third piece, for given two-placement
    prefixes: ``(N,)`` float64.

    ``prefix (N, 2)`` action pairs from ``rows (1, 20)`` with ``pieces`` (c, n) (a second
    action -1 where the first ended the game); ``dead (N,)`` as in ``plan_values``. The
    ``top`` prefixes of highest two-placement value are each continued by every feasible
    placement of each of the 7 pieces; the best placement of each piece is averaged over
    the 7 (a piece with no feasible placement costs the death), as the teacher does over
    its own best plans. The other prefixes keep their two-placement order below all of
    those expectations. ``top`` <= 0: the two-placement values.

    ``depth`` > 1 searches that many unknown pieces (``_ply``): each of the first d - 1
    unknown pieces' ``width`` best placements (by the evaluation of the plan they make) is
    valued in expectation over the next piece, down to the teacher's ply at the last.
    ``depth`` 1 is the teacher's ply (``width`` unused).

    ``sampled (M, S)``: the survival check of a longer horizon. The search is as above, and
    each plan its last searched piece leaves is played on over the S pieces of each of the
    M futures after it, each placed by the evaluation (``_tail_deaths``); the plan is
    charged the death cost times the share of the futures in which that game ends.
    """
    p = tetris_params() if params is None else params
    # the two-placement values (``plan_values``), from one replay that the ply reuses
    replayed = _replayed(rows, prefix, pieces)
    replayed.over = np.asarray(dead, dtype=bool)
    weights, low, death, surface = _params_arrays(rows, p, death_penalty)
    two = replayed.values(weights, low, p.well_column, death, surface)
    n = two.shape[0]
    if top <= 0 or n == 0:
        return two
    order = np.argsort(-two, kind="stable")
    keep = order[: min(top, n)]
    keep = keep[np.isfinite(two[keep]) & ~np.asarray(dead, bool)[keep]]
    if keep.size == 0:
        return two
    plans = replayed.take(keep)  # each plan's replay is its own: the same as replaying these
    plans.over = np.zeros(keep.size, dtype=bool)
    if sampled is not None:
        sampled = np.asarray(sampled, dtype=np.int64)
        if sampled.ndim != 2 or sampled.shape[0] == 0 or sampled.shape[1] == 0:
            raise ValueError(f"sampled futures must be (M, S) pieces, M, S >= 1 "
                             f"(got shape {sampled.shape})")
    expect = _ply(plans, depth, width, two[keep], weights, low, p.well_column, death, surface,
                  sampled=sampled)
    out = two.copy()
    kept = np.zeros(n, dtype=bool)
    kept[keep] = True
    rest = np.flatnonzero(np.isfinite(two) & ~kept)  # ascending, as setdiff1d's
    if rest.size:  # below every expectation, in their two-placement order
        out[rest] = expect.min() - 1.0 - (two[rest].max() - two[rest])
    out[keep] = expect
    return out
