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
from .expert import (
    ELTETRIS_WEIGHTS,
    TetrisParams,
    eltetris_board_terms,
    placement_parts,
    stack_height,
    tetris_board_features,
    tetris_params,
)


def plan_values(rows: np.ndarray, actions: np.ndarray, pieces: np.ndarray, dead: np.ndarray,
                death_penalty: float, params: TetrisParams | None = None) -> np.ndarray:
    """The ``tetris`` evaluation of N plans from one board, ``(N,)`` float64.

    ``rows (1, 20)``: the board the plans start on; ``actions (N, L)``: each plan's action
    ids, -1 after its end (a plan stops at its death or an infeasible action, as the
    samplers pad it); ``pieces (N, L)`` or ``(L,)``: the piece each position places;
    ``dead (N,)``: the plan's imagined game ended (it pays ``params.death`` plus
    ``death_penalty``). Every non-negative action must be feasible where it is played.
    """
    p = tetris_params() if params is None else params
    actions = np.asarray(actions, dtype=np.int64)
    n, length = actions.shape
    pieces = np.broadcast_to(np.asarray(pieces, dtype=np.int64), (n, length))
    cur = np.repeat(np.asarray(rows, dtype=np.int32).reshape(1, T.ROWS), n, axis=0)
    landing = np.zeros(n)
    eroded = np.zeros(n)
    points = np.zeros(n)
    small = np.zeros(n, dtype=bool)
    for h in range(length):
        idx = np.flatnonzero(actions[:, h] >= 0)
        if idx.size == 0:
            break
        after, lines, _, lh, er = placement_parts(cur[idx], pieces[idx, h], actions[idx, h])
        cur[idx] = after
        landing[idx] += lh
        eroded[idx] += er
        points[idx] += T.POINTS[lines]
        small[idx] |= (lines > 0) & (lines < 4)
    low = bool(stack_height(np.asarray(rows).reshape(1, T.ROWS), p.well_column)[0]
               < p.high_stack)
    if low:
        b = tetris_board_features(cur, p.well_column)
        feats = np.column_stack([landing, eroded, b[:, :4], points, b[:, 4], small, b[:, 5]])
        value = feats @ np.asarray(p.weights, dtype=np.float64)
    else:
        w = ELTETRIS_WEIGHTS
        value = (w["landing_height"] * landing + w["eroded_cells"] * eroded
                 + eltetris_board_terms(cur))
    return value - (p.death + death_penalty) * np.asarray(dead, dtype=bool)
