"""A slow, per-cell reference of DESIGN.md sections 1-2, written from the spec alone.

Everything here works on one board at a time, as a list of 20 lists of 10 bools
(row 0 is the top), with plain loops over cells, so that each rule can be checked
against the text of DESIGN.md by eye. ``to_lists`` / ``to_array`` convert from and
to ``(20, 10)`` numpy boards.
"""

from __future__ import annotations

import math

import numpy as np

ROWS, COLS = 20, 10
POINTS = {0: 0, 1: 2, 2: 5, 3: 15, 4: 60}

# DESIGN §1, typed in: pieces I J L O S Z T = 0..6, rotations top row first.
SHAPES = {
    "I": ["1111", "1/1/1/1"],
    "J": ["100/111", "11/10/10", "111/001", "01/01/11"],
    "L": ["001/111", "10/10/11", "111/100", "11/01/01"],
    "O": ["11/11"],
    "S": ["011/110", "10/11/01"],
    "Z": ["110/011", "01/11/10"],
    "T": ["010/111", "10/11/10", "111/010", "01/11/01"],
}
PIECES = "IJLOSZT"


def rotation_mask(piece: int, r: int) -> list[list[bool]]:
    """The bounding-box mask of ``piece`` in rotation ``r``, top row first."""
    text = SHAPES[PIECES[piece]][r]
    return [[ch == "1" for ch in row] for row in text.split("/")]


def n_rotations(piece: int) -> int:
    return len(SHAPES[PIECES[piece]])


def to_lists(board: np.ndarray) -> list[list[bool]]:
    return [[bool(board[i, j]) for j in range(COLS)] for i in range(ROWS)]


def to_array(board: list[list[bool]]) -> np.ndarray:
    return np.array(board, dtype=bool).reshape(ROWS, COLS)


def collides(board: list[list[bool]], mask: list[list[bool]], y: int, x: int) -> bool:
    """Does the mask with its bounding box's top-left at (y, x) overlap a filled cell?"""
    for i, row in enumerate(mask):
        for j, cell in enumerate(row):
            if cell and board[y + i][x + j]:
                return True
    return False


def feasible(board: list[list[bool]], piece: int, action: int) -> bool:
    """DESIGN §1: r below the rotation count, x + width <= 10, no collision at the top."""
    r, x = divmod(action, 10)
    if r >= n_rotations(piece):
        return False
    mask = rotation_mask(piece, r)
    width = len(mask[0])
    if x + width > COLS:
        return False
    return not collides(board, mask, 0, x)


def valid_actions(board: list[list[bool]], piece: int) -> list[bool]:
    return [feasible(board, piece, a) for a in range(40)]


def landing_row(board: list[list[bool]], piece: int, action: int) -> int:
    """Hard drop: from row 0, move down while the next position is inside and free."""
    r, x = divmod(action, 10)
    mask = rotation_mask(piece, r)
    height = len(mask)
    y = 0
    while y + 1 + height <= ROWS and not collides(board, mask, y + 1, x):
        y += 1
    return y


def clear_lines(board: list[list[bool]]) -> tuple[list[list[bool]], int]:
    """Remove every full row; empty rows enter at the top."""
    kept = [list(row) for row in board if not all(row)]
    lines = ROWS - len(kept)
    return [[False] * COLS for _ in range(lines)] + kept, lines


def place(board: list[list[bool]], piece: int, action: int) -> tuple[list[list[bool]], int, bool]:
    """Drop, lock, clear; return ``(board_after, lines, row0_game_over)``. Action feasible."""
    assert feasible(board, piece, action)
    r, x = divmod(action, 10)
    mask = rotation_mask(piece, r)
    y = landing_row(board, piece, action)
    locked = [list(row) for row in board]
    for i, row in enumerate(mask):
        for j, cell in enumerate(row):
            if cell:
                assert not locked[y + i][x + j]
                locked[y + i][x + j] = True
    after, lines = clear_lines(locked)
    return after, lines, any(after[0])


def random_play_board(seed: int, placements: int) -> np.ndarray:
    """A board reached by random feasible play on the per-cell rules (holes, overhangs,
    uneven stacks), as a ``(20, 10)`` bool array; play stops before a top-out."""
    rng = np.random.default_rng(seed)
    board = [[False] * 10 for _ in range(20)]
    for _ in range(placements):
        p = int(rng.integers(7))
        ok = [a for a, f in enumerate(valid_actions(board, p)) if f]
        if not ok:
            break
        after, _, over = place(board, p, int(rng.choice(ok)))
        if over:
            break
        board = after
    return to_array(board)


def column_heights(board: list[list[bool]]) -> list[int]:
    heights = []
    for c in range(COLS):
        h = 0
        for i in range(ROWS):
            if board[i][c]:
                h = ROWS - i
                break
        heights.append(h)
    return heights


def features(board: list[list[bool]]) -> tuple[int, int, int, int]:
    """``holes, height, bump, max_h`` of DESIGN §2."""
    holes = 0
    for c in range(COLS):
        for i in range(ROWS):
            if not board[i][c] and any(board[k][c] for k in range(i)):
                holes += 1
    h = column_heights(board)
    bump = sum(abs(h[c] - h[c + 1]) for c in range(COLS - 1))
    return holes, sum(h), bump, max(h)


def heuristic_score(board: list[list[bool]], lines: int, dead: bool = False,
                    death_penalty: float = 100.0) -> float:
    """``5.0*lines - 0.8*holes - 0.05*height - 0.03*bump - 0.02*max_h`` (- penalty if dead)."""
    holes, height, bump, max_h = features(board)
    v = 5.0 * lines - 0.8 * holes - 0.05 * height - 0.03 * bump - 0.02 * max_h
    if dead:
        v -= death_penalty
    return v


def expert_scores(board: list[list[bool]], piece: int, next_piece: int,
                  death_penalty: float = 100.0) -> list[float]:
    """Brute-force two-piece search with the section-2 score, per first action.

    A first placement that ends the game (row 0 filled, or no feasible action for
    the next piece) scores its own board as a death; otherwise the best second
    placement, with lines summed over both and a death if the second fills row 0.
    Infeasible first actions score ``-inf``.
    """
    scores = []
    for a1 in range(40):
        if not feasible(board, piece, a1):
            scores.append(-math.inf)
            continue
        b1, l1, over1 = place(board, piece, a1)
        seconds = [a2 for a2 in range(40) if feasible(b1, next_piece, a2)]
        if over1 or not seconds:
            scores.append(heuristic_score(b1, l1, True, death_penalty))
            continue
        best = -math.inf
        for a2 in seconds:
            b2, l2, over2 = place(b1, next_piece, a2)
            best = max(best, heuristic_score(b2, l1 + l2, over2, death_penalty))
        scores.append(best)
    return scores


# --------------------------------------------------------------------------- El-Tetris features
# The six features of the El-Tetris evaluation (game/expert.py), one cell at a time.
# Conventions: heights count from the floor, the bottom row (index 19) being height 1;
# the side walls count as filled cells; the floor counts as a filled row below row 19.

def _piece_cells(piece: int, action: int, y: int) -> list[tuple[int, int]]:
    """Board cells ``(row, col)`` of the piece with its bounding box's top at row ``y``."""
    r, x = divmod(action, 10)
    mask = rotation_mask(piece, r)
    return [(y + i, x + j) for i, row in enumerate(mask) for j, cell in enumerate(row) if cell]


def landing_height(board: list[list[bool]], piece: int, action: int) -> float:
    """Height of the middle of the dropped piece: the mean of its lowest and highest cell's
    heights (a flat I on the floor is 1.0, an upright I on the floor 2.5)."""
    y = landing_row(board, piece, action)
    heights = [ROWS - i for i, _ in _piece_cells(piece, action, y)]
    return (min(heights) + max(heights)) / 2


def eroded_cells(board: list[list[bool]], piece: int, action: int) -> int:
    """(rows cleared by the placement) x (cells of the piece that lie in those rows)."""
    y = landing_row(board, piece, action)
    cells = _piece_cells(piece, action, y)
    locked = [list(row) for row in board]
    for i, j in cells:
        locked[i][j] = True
    full = [i for i in range(ROWS) if all(locked[i])]
    removed = sum(1 for i, _ in cells if i in full)
    return len(full) * removed


def row_transitions(board: list[list[bool]]) -> int:
    """Filled/empty changes between horizontal neighbours, walls filled, over all 20 rows
    (so an empty row counts 2)."""
    total = 0
    for i in range(ROWS):
        line = [True] + list(board[i]) + [True]
        total += sum(1 for j in range(COLS + 1) if line[j] != line[j + 1])
    return total


def column_transitions(board: list[list[bool]]) -> int:
    """Filled/empty changes between vertical neighbours, the floor filled; nothing is
    counted above row 0."""
    total = 0
    for c in range(COLS):
        column = [board[i][c] for i in range(ROWS)] + [True]
        total += sum(1 for i in range(ROWS) if column[i] != column[i + 1])
    return total


def holes(board: list[list[bool]]) -> int:
    """Empty cells with a filled cell somewhere above them in their column."""
    return features(board)[0]


def cumulative_wells(board: list[list[bool]]) -> int:
    """Sum over wells of 1 + 2 + ... + depth. A well cell is an empty cell whose left and
    right neighbours are filled (walls count as filled); a well is a vertical run of well
    cells, and its depth is the run's length."""
    def filled(i: int, j: int) -> bool:
        return j < 0 or j >= COLS or board[i][j]

    total = 0
    for c in range(COLS):
        i = 0
        while i < ROWS:
            depth = 0
            while i < ROWS and not board[i][c] and filled(i, c - 1) and filled(i, c + 1):
                depth += 1
                i += 1
            total += depth * (depth + 1) // 2
            i += 1
    return total


ELTETRIS_WEIGHTS = {
    "landing_height": -4.500158825082766,
    "eroded_cells": 3.4181268101392694,
    "row_transitions": -3.2178882868487753,
    "col_transitions": -9.348695305445199,
    "holes": -7.899265427351652,
    "wells": -3.3855972247263626,
}
"""El-Tetris' published weights (typed in from its write-up)."""


def eltetris_board_features(board: list[list[bool]]) -> dict[str, int]:
    """The four board features of El-Tetris, by name."""
    return {"row_transitions": row_transitions(board), "col_transitions": column_transitions(board),
            "holes": holes(board), "wells": cumulative_wells(board)}


def eltetris_placement_features(board: list[list[bool]], piece: int, action: int
                                ) -> dict[str, float]:
    """The two per-placement features of El-Tetris, by name (``action`` feasible)."""
    return {"landing_height": landing_height(board, piece, action),
            "eroded_cells": eroded_cells(board, piece, action)}


def weighted(features_by_name: dict[str, float]) -> float:
    return sum(ELTETRIS_WEIGHTS[k] * v for k, v in features_by_name.items())


def eltetris_expert_scores(board: list[list[bool]], piece: int, next_piece: int,
                           death_penalty: float = 1.0e4) -> list[float]:
    """Brute-force two-piece search with the El-Tetris evaluation, per first action.

    A surviving pair scores both placements' terms plus the final board's terms, minus
    the penalty if the second placement fills row 0. A first placement that fills row 0,
    or leaves no feasible action for the next piece, scores its own placement and board
    terms minus the penalty. Infeasible first actions score ``-inf``.
    """
    scores = []
    for a1 in range(40):
        if not feasible(board, piece, a1):
            scores.append(-math.inf)
            continue
        t1 = weighted(eltetris_placement_features(board, piece, a1))
        b1, _, over1 = place(board, piece, a1)
        seconds = [a2 for a2 in range(40) if feasible(b1, next_piece, a2)]
        if over1 or not seconds:
            scores.append(t1 + weighted(eltetris_board_features(b1)) - death_penalty)
            continue
        best = -math.inf
        for a2 in seconds:
            t2 = weighted(eltetris_placement_features(b1, next_piece, a2))
            b2, _, over2 = place(b1, next_piece, a2)
            v = t1 + t2 + weighted(eltetris_board_features(b2)) - (death_penalty if over2 else 0)
            best = max(best, v)
        scores.append(best)
    return scores


def tetris_board_features(board: list[list[bool]], well: int) -> list[int]:
    """The ``tetris`` evaluation's six board features one cell at a time: El-Tetris' row
    and column transitions, holes and cumulative wells with the well column filled in, the
    filled cells of the well column and the tallest column outside it."""
    masked = [[cell or j == well for j, cell in enumerate(row)] for row in board]
    heights = column_heights(board)
    return [row_transitions(masked), column_transitions(masked), holes(masked),
            cumulative_wells(masked), sum(row[well] for row in board),
            max(h for c, h in enumerate(heights) if c != well)]


def clean_fit(board: list[list[bool]], piece: int, r: int, x: int) -> bool:
    """Dropped from above the board (so the spawn rows do not matter), does the piece come
    to rest with the cell below each of its columns' lowest cells filled (or the floor)?"""
    mask = rotation_mask(piece, r)
    hgt, wid = len(mask), len(mask[0])

    def filled(i: int, j: int) -> bool:
        return i >= ROWS or (i >= 0 and board[i][j])

    y = -hgt
    while not any(mask[i][j] and filled(y + 1 + i, x + j)
                  for i in range(hgt) for j in range(wid)):
        y += 1
    for j in range(wid):
        low = max(i for i in range(hgt) if mask[i][j])
        if not filled(y + low + 1, x + j):
            return False
    return True


def surface_features(board: list[list[bool]], well: int) -> list[int]:
    """The ``tetris`` evaluation's six optional surface terms one cell at a time (see
    ``expert.SURFACE_TERMS``)."""
    misfits = 0
    for piece in range(1, 7):  # J L O S Z T
        fits = False
        for r in range(n_rotations(piece)):
            wid = len(rotation_mask(piece, r)[0])
            for x in range(COLS - wid + 1):
                if x <= well < x + wid:
                    continue
                fits = fits or clean_fit(board, piece, r, x)
        misfits += not fits
    heights = column_heights(board)
    outside = [c for c in range(COLS) if c != well]
    bump = sum(abs(heights[a] - heights[b]) for a, b in zip(outside, outside[1:], strict=False))
    excess = max(heights[c] for c in outside) - 8
    run = []  # the rows of the well's open run, top down
    for i in range(ROWS):
        if board[i][well]:
            break
        run.append(i)
    garbage = sum(any(not board[i][c] and any(board[k][c] for k in range(i)) for c in outside)
                  for i in run)
    ready = 0
    for i in reversed(run):
        if not all(board[i][c] for c in outside):
            break
        ready += 1
    return [misfits, bump, excess * excess if excess > 0 else 0, garbage, max(0, 4 - ready),
            ready]
