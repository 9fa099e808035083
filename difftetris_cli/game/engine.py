"""The Tetris engine of DESIGN.md sections 1-2, batched over boards.

Every public function takes arrays with a leading batch axis: boards are
``(B, 20, 10)`` bool (row 0 is the top), pieces and actions are ``(B,)`` ints.
Internally a board is also kept as ``(B, 20)`` integers, one 10-bit row mask per
row (bit ``c`` is column ``c``); the planner's hot loop stays in that form, and
``pack_rows`` / ``unpack_rows`` convert between the two.

Action id ``a = r * 10 + x``: rotation ``r`` (see ``ROTATIONS``), left column
``x`` of the piece's bounding box.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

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

N_ROTATIONS = np.array([len(r) for r in ROTATIONS], dtype=np.int64)


def _build_tables() -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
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
    return row_masks, heights, static_ok, np.arange(N_ACTIONS)


PIECE_ROWS, PIECE_HEIGHTS, STATIC_FEASIBLE, _ALL_ACTIONS = _build_tables()
"""``PIECE_ROWS[p, a, i]``: row ``i`` of piece ``p`` placed by action ``a`` (0 past its height)."""

_BIT = (1 << np.arange(COLS)).astype(np.int32)
_POPCOUNT = np.array([bin(i).count("1") for i in range(1 << COLS)], dtype=np.int64)


# --------------------------------------------------------------------------- conversions
def pack_rows(boards: np.ndarray) -> np.ndarray:
    """``(B, 20, 10)`` bool -> ``(B, 20)`` int32 row masks."""
    return (np.asarray(boards, dtype=np.int32) @ _BIT).astype(np.int32)


def unpack_rows(rows: np.ndarray) -> np.ndarray:
    """``(B, 20)`` int row masks -> ``(B, 20, 10)`` bool boards."""
    return ((np.asarray(rows)[..., None] >> np.arange(COLS)) & 1).astype(bool)


def pack_board_bytes(board: np.ndarray) -> bytes:
    """One ``(20, 10)`` bool board -> the registry's 25-byte ``numpy.packbits`` form."""
    return np.packbits(np.asarray(board, dtype=bool).reshape(-1)).tobytes()


def unpack_board_bytes(blob: bytes) -> np.ndarray:
    """Inverse of ``pack_board_bytes``."""
    bits = np.unpackbits(np.frombuffer(blob, dtype=np.uint8))[: ROWS * COLS]
    return bits.reshape(ROWS, COLS).astype(bool)


# --------------------------------------------------------------------------- row-mask core
def valid_mask_rows(rows: np.ndarray, pieces: np.ndarray) -> np.ndarray:
    """Feasible actions, ``(B, 20)`` row masks and ``(B,)`` pieces -> ``(B, 40)`` bool."""
    pieces = np.asarray(pieces, dtype=np.int64)
    shapes = PIECE_ROWS[pieces]  # (B, 40, 4)
    top = rows[:, None, :4]  # (B, 1, 4)
    collide = np.any(shapes & top, axis=-1)
    return STATIC_FEASIBLE[pieces] & ~collide


_DROP_OFFSETS = np.arange(ROWS + 1)[:, None] + np.arange(4)[None, :]  # (21, 4)


def place_rows(
    rows: np.ndarray, pieces: np.ndarray, actions: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Hard-drop, lock and clear, on row masks. The actions must be feasible.

    Returns ``(rows_after (B,20), lines (B,), game_over (B,))`` where
    ``game_over`` is the row-0 rule (any cell of row 0 filled after clearing).
    """
    pieces = np.asarray(pieces, dtype=np.int64)
    actions = np.asarray(actions, dtype=np.int64)
    b = rows.shape[0]
    shapes = PIECE_ROWS[pieces, actions]  # (B, 4)
    padded = np.concatenate([rows, np.full((b, 4), FULL_ROW, dtype=rows.dtype)], axis=1)
    windows = padded[:, _DROP_OFFSETS]  # (B, 21, 4): rows y..y+3 for every offset y
    collide = np.any(windows & shapes[:, None, :], axis=-1)  # (B, 21)
    collide[:, ROWS] = True  # the floor always stops the piece
    landing = np.argmax(collide[:, 1:], axis=1)  # first colliding y (>= 1), minus one
    ar = np.arange(b)
    for i in range(4):
        padded[ar, landing + i] |= shapes[:, i]
    out = padded[:, :ROWS]
    full = out == FULL_ROW
    lines = full.sum(axis=1)
    if lines.any():
        order = np.argsort(~full, axis=1, kind="stable")  # full rows first, order kept
        out = np.take_along_axis(out, order, axis=1)
        out[np.arange(ROWS)[None, :] < lines[:, None]] = 0
    return out, lines.astype(np.int64), out[:, 0] != 0


def landing_rows(rows: np.ndarray, pieces: np.ndarray, actions: np.ndarray) -> np.ndarray:
    """Row index of the bounding box's top where each piece locks, ``(B,)``."""
    shapes = PIECE_ROWS[np.asarray(pieces, dtype=np.int64), np.asarray(actions, dtype=np.int64)]
    padded = np.concatenate([rows, np.full((rows.shape[0], 4), FULL_ROW, rows.dtype)], axis=1)
    collide = np.any(padded[:, _DROP_OFFSETS] & shapes[:, None, :], axis=-1)
    collide[:, ROWS] = True
    return np.argmax(collide[:, 1:], axis=1)


def column_heights_rows(rows: np.ndarray) -> np.ndarray:
    """``(B, 20)`` row masks -> ``(B, 10)`` column heights."""
    filled = ((rows[:, :, None] >> np.arange(COLS)) & 1).astype(bool)  # (B, 20, 10)
    first = np.argmax(filled, axis=1)
    return np.where(filled.any(axis=1), ROWS - first, 0)


def features_rows(rows: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """``holes, height, bump, max_h`` of DESIGN §2, each ``(B,)`` int."""
    heights = column_heights_rows(rows)
    filled = _POPCOUNT[rows].sum(axis=1)
    holes = heights.sum(axis=1) - filled
    bump = np.abs(np.diff(heights, axis=1)).sum(axis=1)
    return holes, heights.sum(axis=1), bump, heights.max(axis=1)


HEURISTIC_WEIGHTS = {"lines": 5.0, "holes": -0.8, "height": -0.05, "bump": -0.03, "max_h": -0.02}
DEFAULT_DEATH_PENALTY = 100.0


def heuristic_score_rows(
    rows: np.ndarray,
    lines: np.ndarray,
    dead: np.ndarray | None = None,
    death_penalty: float = DEFAULT_DEATH_PENALTY,
) -> np.ndarray:
    """The section-2 rollout score of boards after ``lines`` cleared lines, ``(B,)`` float64."""
    holes, height, bump, max_h = features_rows(rows)
    w = HEURISTIC_WEIGHTS
    v = (
        w["lines"] * np.asarray(lines, dtype=np.float64)
        + w["holes"] * holes
        + w["height"] * height
        + w["bump"] * bump
        + w["max_h"] * max_h
    )
    if dead is not None:
        v = v - death_penalty * np.asarray(dead, dtype=np.float64)
    return v


# --------------------------------------------------------------------------- bool-board API
def valid_mask(boards: np.ndarray, pieces: np.ndarray) -> np.ndarray:
    """``(B, 20, 10)`` bool boards, ``(B,)`` pieces -> ``(B, 40)`` feasible-action mask."""
    return valid_mask_rows(pack_rows(boards), pieces)


def place(
    boards: np.ndarray, pieces: np.ndarray, actions: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Hard-drop feasible actions: ``(boards (B,20,10), lines (B,), game_over (B,))``."""
    out, lines, over = place_rows(pack_rows(boards), pieces, actions)
    return unpack_rows(out), lines, over


def features(boards: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """``holes, height, bump, max_h`` of ``(B, 20, 10)`` boards, each ``(B,)``."""
    return features_rows(pack_rows(boards))


def heuristic_score(
    boards: np.ndarray,
    lines: np.ndarray,
    dead: np.ndarray | None = None,
    death_penalty: float = DEFAULT_DEATH_PENALTY,
) -> np.ndarray:
    """Section-2 score of ``(B, 20, 10)`` boards; ``dead`` rows lose ``death_penalty``."""
    return heuristic_score_rows(pack_rows(boards), lines, dead, death_penalty)


# --------------------------------------------------------------------------- the real game
def episode_rng(seed: int, episode: int) -> np.random.Generator:
    """Piece generator of episode ``episode`` of a run seeded ``seed`` (common random numbers)."""
    return np.random.default_rng([int(seed), int(episode), 0x7E7])


TERMINATIONS = ("game_over", "max_steps", "infeasible_action")


@dataclass
class StepResult:
    lines: int
    points: int
    reward: float
    done: bool
    termination: str | None


@dataclass
class TetrisGame:
    """One episode of the real game: board, current and next piece, score and termination.

    Pieces are i.i.d. uniform, drawn from ``episode_rng(seed, episode)``: the first
    draw is the current piece, the second the next piece, then one draw per placement.
    """

    seed: int
    episode: int
    max_steps: int = 2000
    rows: np.ndarray = field(init=False)
    piece: int = field(init=False)
    next_piece: int = field(init=False)
    score: int = field(init=False, default=0)
    lines: int = field(init=False, default=0)
    steps: int = field(init=False, default=0)
    done: bool = field(init=False, default=False)
    termination: str | None = field(init=False, default=None)

    def __post_init__(self) -> None:
        self.rng = episode_rng(self.seed, self.episode)
        self.rows = np.zeros((1, ROWS), dtype=np.int32)
        self.piece = int(self.rng.integers(N_PIECES))
        self.next_piece = int(self.rng.integers(N_PIECES))

    @property
    def board(self) -> np.ndarray:
        """The ``(20, 10)`` bool board."""
        return unpack_rows(self.rows)[0]

    def valid_actions(self) -> np.ndarray:
        """``(40,)`` bool feasibility of the current piece."""
        return valid_mask_rows(self.rows, np.array([self.piece]))[0]

    def step(self, action: int) -> StepResult:
        """Execute ``action`` for the current piece. An infeasible action ends the episode
        (``infeasible_action``) without a placement."""
        if self.done:
            raise RuntimeError("episode is over")
        if not self.valid_actions()[action]:
            self.done, self.termination = True, "infeasible_action"
            return StepResult(0, 0, 0.0, True, self.termination)
        self.rows, lines, over = place_rows(self.rows, np.array([self.piece]), np.array([action]))
        n_lines = int(lines[0])
        points = int(POINTS[n_lines])
        self.score += points
        self.lines += n_lines
        self.steps += 1
        self.piece = self.next_piece
        self.next_piece = int(self.rng.integers(N_PIECES))
        game_over = bool(over[0]) or not valid_mask_rows(self.rows, np.array([self.piece]))[0].any()
        reward = points + 0.2 - (10.0 if game_over else 0.0)
        if game_over:
            self.done, self.termination = True, "game_over"
        elif self.steps >= self.max_steps:
            self.done, self.termination = True, "max_steps"
        return StepResult(n_lines, points, reward, self.done, self.termination)


# --------------------------------------------------------------------------- describing a placement
def action_text(action: int) -> str:
    """``r=1 x=3`` for action id 13."""
    return f"r={action // COLS} x={action % COLS}"


def placement(board: np.ndarray, piece: int, action: int) -> dict[str, Any]:
    """Simulate the executed action on ``board`` ``(20, 10)``.

    Returns ``feasible``; when feasible also ``cells`` (``(20, 10)`` bool, the locked
    piece), ``cleared`` (row indices full after the lock), ``after`` (the board after
    clearing) and ``lines``.
    """
    rows = pack_rows(board[None])
    if not valid_mask_rows(rows, np.array([piece]))[0, action]:
        return {"feasible": False}
    top = int(landing_rows(rows, np.array([piece]), np.array([action]))[0])
    cells = np.zeros((ROWS, COLS), dtype=bool)
    for i in range(int(PIECE_HEIGHTS[piece, action])):
        mask = int(PIECE_ROWS[piece, action, i])
        cells[top + i] = [(mask >> c) & 1 == 1 for c in range(COLS)]
    locked = board | cells
    after, lines, _ = place_rows(rows, np.array([piece]), np.array([action]))
    return {"feasible": True, "cells": cells,
            "cleared": [int(y) for y in np.flatnonzero(locked.all(axis=1))],
            "after": unpack_rows(after)[0], "lines": int(lines[0])}
