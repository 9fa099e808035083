"""The pieces and the board's tables of DESIGN.md section 1: sizes, shapes, action ids,
points, and per (piece, action) row masks, heights and static legality.

They live apart from ``engine`` so that the compiled kernels (``kernels``), which the
engine's hot paths call, can read them without importing the engine (no import circle).
``engine`` re-exports every name, so ``engine.PIECE_ROWS`` and the rest stay its API.
"""

from __future__ import annotations

import numpy as np

ROWS, COLS = 20, 10
N_PIECES = 7
N_ACTIONS = 40
PIECE_NAMES = "IJLOSZT"
FULL_ROW = (1 << COLS) - 1
POINTS = np.array([0, 2, 5, 15, 60], dtype=np.int64)
"""Points of a placement by the number of lines it clears (0..4)."""

_SHAPES: dict[str, list[str]] = {
    "I": ["1111", "1/1/1/1"],
    "J": ["100/111", "11/10/10", "111/001", "01/01/11"],
    "L": ["001/111", "10/10/11", "111/100", "11/01/01"],
    "O": ["11/11"],
    "S": ["011/110", "10/11/01"],
    "Z": ["110/011", "01/11/10"],
    "T": ["010/111", "10/11/10", "111/010", "01/11/01"],
}

ROTATIONS: list[list[np.ndarray]] = [
    [np.array([[ch == "1" for ch in row] for row in shape.split("/")], dtype=bool)
     for shape in _SHAPES[name]]
    for name in PIECE_NAMES
]
"""``ROTATIONS[piece][r]`` is the bounding-box mask, top row first."""


def _build_tables() -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per (piece, action): row masks shifted to x, height, cell count, static legality."""
    row_masks = np.zeros((N_PIECES, N_ACTIONS, 4), dtype=np.int32)
    heights = np.ones((N_PIECES, N_ACTIONS), dtype=np.int64)
    static_ok = np.zeros((N_PIECES, N_ACTIONS), dtype=bool)
    for p, rots in enumerate(ROTATIONS):
        for r, shape in enumerate(rots):
            h, w = shape.shape
            for x in range(COLS - w + 1):
                a = r * COLS + x
                static_ok[p, a] = True
                heights[p, a] = h
                for i in range(h):
                    bits = sum(1 << (x + j) for j in range(w) if shape[i, j])
                    row_masks[p, a, i] = bits
    return row_masks, heights, static_ok


PIECE_ROWS, PIECE_HEIGHTS, STATIC_FEASIBLE = _build_tables()
"""``PIECE_ROWS[p, a, i]``: row ``i`` of piece ``p`` placed by action ``a`` (0 past its height)."""

_BIT = (1 << np.arange(COLS)).astype(np.int32)
_POPCOUNT = np.array([bin(i).count("1") for i in range(1 << COLS)], dtype=np.int64)
