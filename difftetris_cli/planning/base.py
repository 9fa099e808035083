"""Planners: one object, one call, ``plan(state) -> Decision`` (the registry's row).

* ``ExpertPlanner``: the two-piece heuristic search of DESIGN §3.
* ``DiffusionPlanner``: sample K candidates from the PlanDenoiser, simulate,
  rerank (heuristic / dqn / hybrid), play the first action of the best (§5-6).
* ``DQNPlanner``: the critic as a greedy policy (argmax over feasible Q).
"""

from __future__ import annotations

import copy
import time
from dataclasses import dataclass, fields
from typing import Any, Protocol, runtime_checkable

import numpy as np

from ..errors import UserError
from ..game import engine as T
from ..game.expert import DEFAULT_EXPERT_EVAL, expert_scores


class PlanningError(UserError):
    """A planner or network that cannot be built or run as asked (one line for the user)."""


@runtime_checkable
class Planner(Protocol):
    """What the evaluation runner needs of a planner (jannerm/diffuser's policy shape):
    ``start_episode(seed, episode)`` seeds its own randomness for that episode, and
    ``plan(state)`` returns the ``Decision`` the registry records, whose ``action`` is
    played."""

    def start_episode(self, seed: int, episode: int) -> None: ...

    def plan(self, state: PlanState) -> Decision: ...


@dataclass
class PlannerOptions:
    """The diffusion planner's options: one definition for ``eval``'s config and
    ``bench``'s (each subclasses it and adds its own)."""

    K: int = 64
    H: int = 4
    S: int = 8
    tau: float = 1.0
    constraint: str = "mask"
    rerank: str = "heuristic"
    alpha: float = 0.05
    death_penalty: float = T.DEFAULT_DEATH_PENALTY
    precision: str = "fp32"
    compile: bool = False

    def planner_options(self) -> dict[str, Any]:
        """These fields only, as keyword arguments of ``DiffusionPlanner``."""
        return {f.name: getattr(self, f.name) for f in fields(PlannerOptions)}


@dataclass
class PlanState:
    """What the agent observes, plus (only for ``--oracle-pieces``) the true future."""

    rows: np.ndarray  # (1, 20) row masks
    piece: int
    next_piece: int
    future_rng: np.random.Generator | None = None  # the game's generator (never advanced here)

    def true_future(self, n: int) -> np.ndarray:
        """The ``n`` pieces the real game will draw after ``next_piece`` (oracle ablation)."""
        if self.future_rng is None or n <= 0:
            return np.zeros(max(n, 0), dtype=np.int64)
        rng = copy.deepcopy(self.future_rng)
        return np.array([int(rng.integers(T.N_PIECES)) for _ in range(n)], dtype=np.int64)


@dataclass
class Decision:
    """One planning step, exactly what a ``decisions`` row records."""

    action: int
    chosen: int
    n_usable: int
    masked_fraction: float
    rollout_scores: np.ndarray  # (K,) float32, -inf for unusable candidates
    dqn_values: np.ndarray | None
    regret: float
    latency_ms: float


def decision_regret(rollout_scores: np.ndarray, chosen: int) -> float:
    """max over usable candidates of the rollout score minus the chosen one's (0 if none)."""
    scores = np.asarray(rollout_scores, dtype=np.float64)
    usable = np.isfinite(scores)
    if not usable.any() or not usable[chosen]:
        return 0.0
    return float(scores[usable].max() - scores[chosen])


class ExpertPlanner:
    """The heuristic expert as a planner: candidates are the 40 first actions."""

    def __init__(self, evaluation: str = DEFAULT_EXPERT_EVAL,
                 death_penalty: float = T.DEFAULT_DEATH_PENALTY):
        self.evaluation = evaluation
        self.death_penalty = death_penalty

    def start_episode(self, seed: int, episode: int) -> None:  # no randomness
        return None

    def plan(self, state: PlanState) -> Decision:
        t0 = time.perf_counter()
        choice = expert_scores(state.rows, state.piece, state.next_piece, self.evaluation,
                               self.death_penalty)
        scores = choice.scores.astype(np.float32)
        feasible = np.isfinite(scores)
        latency = (time.perf_counter() - t0) * 1e3
        return Decision(
            action=choice.action, chosen=choice.action, n_usable=int(feasible.sum()),
            masked_fraction=float(1.0 - feasible.mean()), rollout_scores=scores,
            dqn_values=None, regret=decision_regret(scores, choice.action), latency_ms=latency,
        )
