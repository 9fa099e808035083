"""Per-plan values beyond the rollout score: the MPC return.

``replay`` plays N plans from one start board with the engine's plan replay
(``engine.replay_plans``: batched over plans, a loop over the horizon) and collects what
the reranks need: the El-Tetris per-placement terms (landing height, eroded cells;
``game.expert.placement_terms``), the discounted sum of the critic's own training reward
along the plan, the final board, its lines, whether the imagined game ended, and how
many placements were made. Action -1 ends a plan early (the v2 sampler's padding); an
infeasible action makes the plan unusable.
"""

from __future__ import annotations

import numpy as np

from ..game import engine as T
from ..game.expert import placement_terms


def replay(start_rows: np.ndarray, actions: np.ndarray, pieces: np.ndarray,
           gamma: float = 0.9, reward: str = "shaped") -> T.PlanReplay:
    """Play ``actions (N, H)`` (-1: stop) from ``start_rows (1, 20)``; ``pieces (N, H+1)``
    are the pieces each position places, then the one after the plan (for the death rule).

    The result's ``terms`` are the El-Tetris placement terms and ``discounted_return``
    is ``sum_t gamma^t r_t`` of the critic's reward ``reward`` (``engine.REWARDS``)."""
    return T.replay_plans(start_rows, actions, pieces, place=placement_terms, reward=reward,
                          gamma=gamma)


def mpc_values(r: T.PlanReplay, leaf_values: np.ndarray, gamma: float) -> np.ndarray:
    """The textbook MPC value: the plan's discounted rewards plus ``gamma^L`` times the
    critic's value of the leaf (0 where the imagined game ended); ``-inf`` if unusable."""
    leaf = np.where(r.dead, 0.0, np.asarray(leaf_values, dtype=np.float64))
    v = r.discounted_return + gamma ** r.placements * leaf
    return np.where(r.usable, v, -np.inf)
