"""Per-plan values beyond the rollout score: El-Tetris at the leaf and the MPC return.

``replay`` plays N plans from one start board with the engine (batched over plans, a
loop over the horizon) and collects what the reranks need: the El-Tetris per-placement
terms (landing height, eroded cells; ``game.expert.placement_terms``), the discounted sum
of the critic's own training reward along the plan, the final board, its lines, whether
the imagined game ended, and how many placements were made. Action -1 ends a plan early
(the v2 sampler's padding); an infeasible action makes the plan unusable.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..game import engine as T
from ..game.expert import eltetris_board_terms, placement_terms
from ..game.training import ENV_STEP_REWARD, TOP_OUT_REWARD, shaped_reward

REWARD_KINDS = ("env", "shaped")


@dataclass
class Replay:
    """What ``replay`` measured for N plans (all arrays have a leading axis N)."""

    rows: np.ndarray  # (N, 20) final board (or the one the game ended on)
    lines: np.ndarray  # (N,) lines cleared
    dead: np.ndarray  # (N,) the imagined game ended (top-out or no move for the next piece)
    usable: np.ndarray  # (N,) no infeasible action
    placements: np.ndarray  # (N,) placements made
    eltetris_terms: np.ndarray  # (N,) sum of El-Tetris per-placement terms
    discounted_return: np.ndarray  # (N,) sum_t gamma^t r_t of the critic's reward


def replay(start_rows: np.ndarray, actions: np.ndarray, pieces: np.ndarray,
           gamma: float = 0.9, reward: str = "shaped") -> Replay:
    """Play ``actions (N, H)`` (-1: stop) from ``start_rows (1, 20)``; ``pieces (N, H+1)``
    are the pieces each position places, then the one after the plan (for the death rule)."""
    actions = np.asarray(actions, dtype=np.int64)
    pieces = np.asarray(pieces, dtype=np.int64)
    n, H = actions.shape
    rows = np.repeat(np.asarray(start_rows, dtype=np.int32).reshape(1, T.ROWS), n, axis=0)
    lines = np.zeros(n, np.int64)
    dead = np.zeros(n, bool)
    usable = np.ones(n, bool)
    placements = np.zeros(n, np.int64)
    terms = np.zeros(n, np.float64)
    ret = np.zeros(n, np.float64)
    going = np.ones(n, bool)
    for h in range(H):
        idx = np.flatnonzero(going & (actions[:, h] >= 0))
        going[:] = False
        going[idx] = True
        if idx.size == 0:
            break
        p, a = pieces[idx, h], actions[idx, h]
        ok = T.valid_mask_rows(rows[idx], p)[np.arange(idx.size), a]
        usable[idx[~ok]] = False
        going[idx[~ok]] = False
        idx, p, a = idx[ok], p[ok], a[ok]
        before = rows[idx]
        after, n_lines, over, t = placement_terms(before, p, a)
        stuck = over | ~T.valid_mask_rows(after, pieces[idx, h + 1]).any(axis=1)
        if reward == "shaped":
            r = shaped_reward(before, after, n_lines, stuck)
        else:
            r = T.POINTS[n_lines] + ENV_STEP_REWARD + TOP_OUT_REWARD * stuck
        ret[idx] += gamma ** h * r
        terms[idx] += t
        rows[idx] = after
        lines[idx] += n_lines
        placements[idx] += 1
        dead[idx] |= stuck
        going[idx[stuck]] = False
    return Replay(rows, lines, dead, usable, placements, terms, ret)


def eltetris_leaf_scores(r: Replay, death_penalty: float) -> np.ndarray:
    """El-Tetris value of each plan: its placement terms plus the board terms of its final
    board, minus ``death_penalty`` when its imagined game ended; ``-inf`` if unusable."""
    v = r.eltetris_terms + eltetris_board_terms(r.rows) - death_penalty * r.dead
    return np.where(r.usable, v, -np.inf)


def mpc_values(r: Replay, leaf_values: np.ndarray, gamma: float) -> np.ndarray:
    """The textbook MPC value: the plan's discounted rewards plus ``gamma^L`` times the
    critic's value of the leaf (0 where the imagined game ended); ``-inf`` if unusable."""
    leaf = np.where(r.dead, 0.0, np.asarray(leaf_values, dtype=np.float64))
    v = r.discounted_return + gamma ** r.placements * leaf
    return np.where(r.usable, v, -np.inf)
