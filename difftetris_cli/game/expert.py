"""The heuristic expert of DESIGN.md §3: a batched two-piece search.

For the current piece c and the next piece n it places every feasible a_c, then
every feasible a_n on each result (at most 40 x 40 boards in one batched call),
evaluates the final boards, and scores each a_c by its best continuation.

Two board evaluations are available:

* ``heuristic``: the section-2 rollout score (lines over both placements).
* ``eltetris`` (the default for data generation): El-Tetris' six features
  (landing height, eroded piece cells, row and column transitions, holes,
  cumulative wells) with its published weights, summed over the two placements
  for the per-placement terms. It is far stronger than the section-2 score
  (see docs/reproduction.md), so the dataset it produces is cleaner.

A placement that ends the game (row 0 filled, or no feasible move for the next
piece) costs ``death_penalty``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from . import engine as T

ELTETRIS_WEIGHTS = {
    "landing_height": -4.500158825082766,
    "eroded_cells": 3.4181268101392694,
    "row_transitions": -3.2178882868487753,
    "col_transitions": -9.348695305445199,
    "holes": -7.899265427351652,
    "wells": -3.3855972247263626,
}
EXPERT_EVALS = ("eltetris", "heuristic")
DEFAULT_EXPERT_EVAL = "eltetris"
"""El-Tetris reaches the 2000 cap in 20/20 episodes, the section-2 score in 15/20 (docs)."""
EXPERT_DEATH_PENALTY = 1.0e4

_WALLED = np.arange(1 << T.COLS)
_ROW_TRANSITIONS = np.array(
    [bin(((r << 1) | 1 | (1 << (T.COLS + 1))) ^ (((r << 1) | 1 | (1 << (T.COLS + 1))) >> 1))
     .count("1") - 1 for r in _WALLED],
    dtype=np.int64,
)
"""Filled/empty changes along a row with both walls counted as filled."""


def placement_terms(
    rows: np.ndarray, pieces: np.ndarray, actions: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Place and return ``(rows_after, lines, game_over, landing_height + eroded term)``."""
    y = T.landing_rows(rows, pieces, actions)
    shapes = T.PIECE_ROWS[pieces, actions]
    h = T.PIECE_HEIGHTS[pieces, actions]
    after, lines, over = T.place_rows(rows, pieces, actions)
    # eroded cells: (lines cleared) x (piece cells in the cleared rows)
    locked = rows.copy()
    ar = np.arange(rows.shape[0])
    piece_cells_in_full = np.zeros(rows.shape[0], dtype=np.int64)
    for i in range(4):
        r = np.minimum(y + i, T.ROWS - 1)
        valid = shapes[:, i] != 0
        merged = locked[ar, r] | shapes[:, i]
        piece_cells_in_full += np.where(valid & (merged == T.FULL_ROW),
                                        T._POPCOUNT[shapes[:, i]], 0)
    landing_height = T.ROWS - y - (h - 1) / 2.0
    w = ELTETRIS_WEIGHTS
    term = w["landing_height"] * landing_height + w["eroded_cells"] * lines * piece_cells_in_full
    return after, lines, over, term


def eltetris_board_terms(rows: np.ndarray) -> np.ndarray:
    """Board part of the El-Tetris evaluation, ``(B,)``."""
    w = ELTETRIS_WEIGHTS
    row_t = _ROW_TRANSITIONS[rows].sum(axis=1)
    below = np.concatenate([rows[:, 1:], np.full((rows.shape[0], 1), T.FULL_ROW, rows.dtype)], 1)
    col_t = T._POPCOUNT[rows ^ below].sum(axis=1)
    holes, _, _, _ = T.features_rows(rows)
    filled = T.unpack_rows(rows)
    left = np.pad(filled, ((0, 0), (0, 0), (1, 0)), constant_values=True)[:, :, :-1]
    right = np.pad(filled, ((0, 0), (0, 0), (0, 1)), constant_values=True)[:, :, 1:]
    well = ~filled & left & right
    run = np.zeros((rows.shape[0], T.COLS), dtype=np.int64)
    wells = np.zeros(rows.shape[0], dtype=np.int64)
    for i in range(T.ROWS):
        run = np.where(well[:, i], run + 1, 0)
        wells += run.sum(axis=1)
    return (w["row_transitions"] * row_t + w["col_transitions"] * col_t
            + w["holes"] * holes + w["wells"] * wells)


@dataclass
class ExpertChoice:
    action: int
    scores: np.ndarray  # (40,) float64, -inf for infeasible first actions


def expert_scores(
    rows: np.ndarray, piece: int, next_piece: int, evaluation: str = "eltetris",
    death_penalty: float = EXPERT_DEATH_PENALTY,
) -> ExpertChoice:
    """Score the 40 first actions of ``piece`` on one board (``rows`` is ``(1, 20)``)."""
    scores = np.full(T.N_ACTIONS, -np.inf)
    first = np.flatnonzero(T.valid_mask_rows(rows, np.array([piece]))[0])
    if first.size == 0:
        return ExpertChoice(0, scores)
    n1 = first.size
    base = np.repeat(rows, n1, axis=0)
    p1 = np.full(n1, piece)
    r1, l1, over1, t1 = placement_terms(base, p1, first)
    m2 = T.valid_mask_rows(r1, np.full(n1, next_piece)) & ~over1[:, None]
    i1, a2 = np.nonzero(m2)
    r2, l2, over2, t2 = placement_terms(r1[i1], np.full(i1.size, next_piece), a2)
    if evaluation == "heuristic":
        v2 = T.heuristic_score_rows(r2, l1[i1] + l2, over2, death_penalty)
        v1_dead = T.heuristic_score_rows(r1, l1, np.ones(n1, bool), death_penalty)
    elif evaluation == "eltetris":
        v2 = t1[i1] + t2 + eltetris_board_terms(r2) - death_penalty * over2
        v1_dead = t1 + eltetris_board_terms(r1) - death_penalty
    else:
        raise ValueError(f"unknown expert evaluation {evaluation!r}")
    best = np.full((n1, T.N_ACTIONS), -np.inf)
    best[i1, a2] = v2
    v1 = best.max(axis=1)
    dead_first = ~m2.any(axis=1)
    v1[dead_first] = v1_dead[dead_first]
    scores[first] = v1
    return ExpertChoice(int(np.argmax(scores)), scores)
