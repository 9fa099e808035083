"""Board features of the learned value (``planning.value``): numpy, batched, no model.

A value of the future must see what the score pays for: how many rows stand ready for a
tetris (nine cells filled, the well cell empty), how deep the open well is, and what
threatens the game (holes, height, a rough surface). ``value_features`` gives, per board,

* the 10 column heights and the 10 columns' hole counts;
* the score-seeking teacher's six board features (``expert.tetris_board_features``: row
  and column transitions, holes and cumulative wells with the well column counted as
  filled, cells in the well column, the tallest column outside it);
* DESIGN §2's bumpiness, summed height and tallest column;
* the rows ready for a tetris (full but for the well cell), how many of them the open
  well reaches from above (the lines an I piece dropped in the well would clear, up to
  4), and the filled cells modulo 40 as a phase of the tetris cycle (sin, cos);
* the filled cells.

All ``(B, N_FEATURES)`` float32, raw (the model standardises them). The well is the
teacher's (``TetrisParams.well_column``, the rightmost column).
"""

from __future__ import annotations

import numpy as np

from . import engine as T
from .expert import tetris_board_features

WELL_COLUMN = T.COLS - 1
"""The column the value's well features look at (the teacher's well)."""
FEATURE_NAMES = (
    *(f"height_{c}" for c in range(T.COLS)), *(f"holes_{c}" for c in range(T.COLS)),
    "row_transitions", "col_transitions", "holes_outside_well", "wells", "well_cells",
    "max_height_outside_well", "bumpiness", "height_sum", "max_height",
    "ready_rows", "reachable_ready", "phase_sin", "phase_cos", "cells",
)
N_FEATURES = len(FEATURE_NAMES)


def _cells(rows: np.ndarray) -> np.ndarray:
    """``(B, 20, 10)`` bool cells of ``(B, 20)`` row masks (column c is bit c)."""
    return ((rows[:, :, None] >> np.arange(T.COLS)) & 1).astype(bool)


def reachable_ready(rows: np.ndarray, well_column: int = WELL_COLUMN) -> np.ndarray:
    """Lines an I piece dropped upright into the well column would clear now, ``(B,)``:
    the ready rows (full but for the well cell) among the 4 rows it would fill."""
    bit = 1 << well_column
    filled = (rows & bit) != 0  # (B, 20)
    # the I lands on the first filled well cell (or the floor): it fills the 4 rows above
    depth = np.where(filled.any(axis=1), np.argmax(filled, axis=1), T.ROWS)  # first filled row
    ready = rows == (T.FULL_ROW ^ bit)
    idx = depth[:, None] - 1 - np.arange(4)[None, :]  # the 4 rows the I would occupy
    ok = idx >= 0
    got = np.take_along_axis(ready, np.clip(idx, 0, T.ROWS - 1), axis=1) & ok
    # only a full I fits: it needs four free rows above the landing cell
    return np.where(depth >= 4, got.sum(axis=1), 0)


def value_features(rows: np.ndarray, well_column: int = WELL_COLUMN) -> np.ndarray:
    """``(B, 20)`` row masks -> ``(B, N_FEATURES)`` float32 (``FEATURE_NAMES``)."""
    rows = np.asarray(rows).astype(np.int64).reshape(-1, T.ROWS)
    cells = _cells(rows)
    covered = np.logical_or.accumulate(cells, axis=1)
    heights = covered.sum(axis=1)  # (B, 10): 20 - first filled row
    col_holes = (covered & ~cells).sum(axis=1)
    teacher = tetris_board_features(rows, well_column)
    bump = np.abs(np.diff(heights, axis=1)).sum(axis=1)
    bit = 1 << well_column
    ready = (rows == (T.FULL_ROW ^ bit)).sum(axis=1)
    n_cells = cells.sum(axis=(1, 2))
    phase = 2 * np.pi * (n_cells % 40) / 40.0
    out = np.column_stack([
        heights, col_holes, teacher, bump, heights.sum(axis=1), heights.max(axis=1),
        ready, reachable_ready(rows, well_column), np.sin(phase), np.cos(phase), n_cells,
    ])
    return out.astype(np.float32)
