"""Realistic mid-game states for benchmarks: boards from seeded expert play, spread over
stack heights, deterministic for a seed."""

from __future__ import annotations

import functools
import math
from collections.abc import Sequence

import numpy as np

from . import engine as T
from . import seeds
from .expert import expert_scores

HEIGHT_BINS: tuple[tuple[int, int], ...] = ((0, 4), (5, 8), (9, 12))
"""Max column height ranges of the bench states (low, middle and high stacks)."""
EXPLORATION = (0.0, 0.1, 0.2)
"""Share of random moves of the expert in episodes 0, 1, 2 (mod 3), for higher stacks."""


def max_height(rows: np.ndarray) -> int:
    """Largest column height of one ``(1, 20)`` board."""
    return int(T.column_heights_rows(rows).max())


def realistic_states(n: int, seed: int = 0,
                     bins: Sequence[tuple[int, int]] = HEIGHT_BINS
                     ) -> list[tuple[np.ndarray, int, int]]:
    """``n`` deterministic ``(rows (1,20), piece, next_piece)`` from expert play, spread over
    stack-height ``bins``.

    The section-2 expert plays episodes of run seed ``seed`` (at most 300
    placements each); episode ``e`` takes a random feasible move with probability
    ``EXPLORATION[e % 3]`` (a seeded generator), so that middle and high stacks
    occur too. From the 5th placement on, every 3rd state is filed by its max
    column height. The result interleaves the bins (low, middle, high, low, ...),
    so any prefix covers every height; a bin that stays short is filled from the
    others. Cached per process (callers must not modify the arrays).
    """
    return list(_realistic_states(int(n), int(seed), tuple(tuple(b) for b in bins)))


@functools.lru_cache(maxsize=8)
def _realistic_states(n: int, seed: int, bins: tuple[tuple[int, int], ...],
                      stride: int = 3, max_episodes: int = 60
                      ) -> tuple[tuple[np.ndarray, int, int], ...]:
    quota = math.ceil(n / len(bins))
    found: list[list[tuple[np.ndarray, int, int]]] = [[] for _ in bins]

    def full() -> bool:
        return all(len(f) >= quota for f in found)

    for episode in range(max_episodes):
        if full():
            break
        eps = EXPLORATION[episode % len(EXPLORATION)]
        game = T.TetrisGame(seed, episode, max_steps=300)
        rng = np.random.default_rng([seed, episode, seeds.REALISTIC_STATES])
        while not game.done and not full():
            if game.steps >= 5 and game.steps % stride == 0:
                h = max_height(game.rows)
                for b, (lo, hi) in enumerate(bins):
                    if lo <= h <= hi and len(found[b]) < quota:
                        found[b].append((game.rows.copy(), game.piece, game.next_piece))
            if rng.random() < eps:
                action = int(rng.choice(np.flatnonzero(game.valid_actions())))
            else:
                action = expert_scores(game.rows, game.piece, game.next_piece,
                                       "heuristic", T.DEFAULT_DEATH_PENALTY).action
            game.step(action)
    out: list[tuple[np.ndarray, int, int]] = []
    for i in range(max(len(f) for f in found)):
        out.extend(f[i] for f in found if i < len(f))
    if not out:
        raise RuntimeError("expert play produced no bench states")
    while len(out) < n:  # a short bin: repeat the set (still deterministic)
        out.extend(out[: n - len(out)])
    return tuple(out[:n])
