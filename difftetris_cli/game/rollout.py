"""The teacher's cheap policy, played on: a batched rollout of many boards over given pieces.

The rollout policy is the score-seeking teacher's two-piece search without its expectimax
ply (``expert.tetris_scores_among``: the ``tetris`` evaluation, the next piece known),
restricted to the ``ROLLOUT_POLICY_TOP`` best first placements by the same evaluation of
the one placement: a fixed policy, the same on every board and every call, with no model
in it, so a planner that compares its candidates by rolling each one out with it is a
rollout algorithm in Bertsekas' sense (on common futures: the same pieces for every
candidate). Every step is one batched call over the boards still alive.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from . import engine as T
from .expert import tetris_scores_among

ROLLOUT_POLICY_TOP = 4
"""First placements the rollout policy's two-piece search considers: the best this many by
the one-placement value (all of them cost about 8x as much)."""


def teacher_policy(rows: np.ndarray, pieces: np.ndarray, next_pieces: np.ndarray,
                   top: int = ROLLOUT_POLICY_TOP) -> np.ndarray:
    """The rollout policy's placement of ``pieces[b]`` on ``rows[b]`` with ``next_pieces[b]``
    known, ``(B,)`` action ids; -1 where the piece has no feasible placement. Ties go to
    the better one-placement value, then the lower action id."""
    b = rows.shape[0]
    every = np.broadcast_to(np.arange(T.N_ACTIONS), (b, T.N_ACTIONS))
    one = tetris_scores_among(rows, pieces, np.full(b, -1), every)
    order = np.argsort(-one, axis=1, kind="stable")[:, :top]
    props = np.where(np.isfinite(np.take_along_axis(one, order, axis=1)), order, -1)
    two = tetris_scores_among(rows, pieces, next_pieces, props)
    act = props[np.arange(b), np.argmax(two, axis=1)]
    return np.where(np.isfinite(two).any(axis=1), act, -1)


@dataclass
class Rollout:
    """Where B rollouts ended."""

    rows: np.ndarray  # (B, 20) int32: the last board (the one the game ended on, if it did)
    points: np.ndarray  # (B,) int64: the game's points over the rollout
    dead: np.ndarray  # (B,) bool: the game ended (a top-out, or no place for a piece)
    actions: np.ndarray  # (B, L) int64: the placements, -1 after the game ended


def teacher_rollout(rows: np.ndarray, pieces: np.ndarray) -> Rollout:
    """Play ``teacher_policy`` for L placements from each of ``rows (B, 20)``.

    ``pieces (B, L + 1)``: rollout b places ``pieces[b, 0..L-1]``; ``pieces[b, L]`` is the
    piece after it, which must have a feasible placement on the last board (the samplers'
    death rule for a plan). A rollout stops where its game ends."""
    rows = np.array(rows, dtype=np.int32, copy=True).reshape(-1, T.ROWS)
    pieces = np.asarray(pieces, dtype=np.int64)
    b, length = rows.shape[0], pieces.shape[1] - 1
    points = np.zeros(b, dtype=np.int64)
    dead = np.zeros(b, dtype=bool)
    actions = np.full((b, max(length, 0)), -1, dtype=np.int64)
    for j in range(length):
        live = np.flatnonzero(~dead)
        if live.size == 0:
            break
        act = teacher_policy(rows[live], pieces[live, j], pieces[live, j + 1])
        dead[live[act < 0]] = True
        go = live[act >= 0]
        after, lines, over = T.place_rows(rows[go], pieces[go, j], act[act >= 0])
        rows[go], actions[go, j] = after, act[act >= 0]
        points[go] += T.POINTS[lines]
        dead[go] |= over
    if length >= 0:
        live = np.flatnonzero(~dead)
        if live.size:
            blocked = ~T.valid_mask_rows(rows[live], pieces[live, length]).any(axis=1)
            dead[live[blocked]] = True
    return Rollout(rows, points, dead, actions)
