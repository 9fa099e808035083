"""Planners: one object, one call, ``plan(state) -> Decision`` (the registry's row).

Shared by every planner: the ``Planner`` protocol, what it observes (``PlanState``), what
it returns (``Decision``), regret, the options every plan-model planner shares
(``PlannerOptions``), the ``Architecture`` record of a plan model (its table is
``planning.architectures``), and ``ExpertPlanner``, the two-piece search of DESIGN §3.
The plan-model planners are ``maskgit.planner.DiffusionPlanner`` and
``causal.planner.PlannerV2``; ``critic.DQNPlanner`` is the critic as a greedy policy.
"""

from __future__ import annotations

import copy
import time
from collections.abc import Callable
from dataclasses import dataclass, fields
from typing import Any, Protocol, runtime_checkable

import numpy as np

from ..errors import OptionError, UserError
from ..game import engine as T
from ..game.expert import DEFAULT_EXPERT_EVAL, expert_scores
from .timing import NO_TIMER

CONSTRAINTS = ("mask", "none")
"""``--constraint``: ``mask`` masks infeasible actions' logits, so every sampled action is
legal; ``none`` samples without the mask (a plan may hold an infeasible action)."""

CRITIC_RERANKS = ("dqn", "hybrid", "mpc")
"""The ``--rerank`` values that need the critic (``--dqn``), whichever planner ranks."""


class PlanningError(UserError):
    """A planner or network that cannot be built or run as asked (one line for the user)."""


def check_horizon(H: int, trained: int) -> None:
    """Refuse a plan horizon ``H`` above the plan model's trained horizon ``trained``
    (its ``cfg.horizon``: positions it has no embedding for) as an ``OptionError`` on
    ``H``. Every planner and the bench call this before sampling."""
    if H > trained:
        raise OptionError("H", f"{H} exceeds the denoiser's trained horizon {trained}; "
                               f"use at most {trained}")


@runtime_checkable
class Planner(Protocol):
    """What the evaluation runner needs of a planner (jannerm/diffuser's policy shape):
    ``start_episode(seed, episode)`` seeds its own randomness for that episode, and
    ``plan(state)`` returns the ``Decision`` the registry records, whose ``action`` is
    played. ``prepare()`` does any one-off work (compiling graphs) outside a decision's
    latency, and ``timer`` (a ``timing.StageTimer`` or ``NO_TIMER``) receives the stage
    times of ``plan`` for the bench's breakdown."""

    timer: Any

    def start_episode(self, seed: int, episode: int) -> None: ...

    def prepare(self) -> None: ...

    def plan(self, state: PlanState) -> Decision: ...


@dataclass
class PlannerOptions:
    """The options every plan-model planner shares: one definition for ``eval``'s config
    and ``bench``'s (each subclasses it, with ``architectures.ArchitectureOptions`` for the
    options of one architecture only)."""

    K: int = 64
    H: int = 4
    tau: float = 1.0
    constraint: str = "mask"
    rerank: str = "heuristic"
    alpha: float = 0.05
    death_penalty: float = T.DEFAULT_DEATH_PENALTY

    def planner_options(self) -> dict[str, Any]:
        """These fields only, as keyword arguments of a planner's constructor."""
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


def zscore(values: np.ndarray, pool: np.ndarray) -> np.ndarray:
    """z-score of ``values`` over ``pool``; 0 outside it and when the std is 0."""
    z = np.zeros(values.shape, dtype=np.float64)
    if pool.sum() == 0:
        return z
    v = values[pool].astype(np.float64)
    std = v.std()
    if std > 0:
        z[pool] = (v - v.mean()) / std
    return z


class ExpertPlanner:
    """The heuristic expert as a planner: candidates are the 40 first actions."""

    def __init__(self, evaluation: str = DEFAULT_EXPERT_EVAL,
                 death_penalty: float = T.DEFAULT_DEATH_PENALTY):
        self.evaluation = evaluation
        self.death_penalty = death_penalty
        self.timer = NO_TIMER

    def start_episode(self, seed: int, episode: int) -> None:  # no randomness
        return None

    def prepare(self) -> None:  # nothing to build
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


@dataclass(frozen=True)
class Architecture:
    """What the rest of the program needs to know of one plan-model architecture."""

    name: str
    """The architecture's name (stored as ``arch`` in every eval and bench record)."""
    summary: str
    """One line for people: what the model is."""
    shipped: str
    """The name of its shipped checkpoint (``--denoiser NAME``)."""
    checkpoint_format: str
    """The ``format`` entry of its checkpoints' metadata: how a file names its architecture."""
    model_config: Callable[[], type]
    """``model_config()``: the model's config dataclass (``train-denoiser``'s model options
    and their defaults), imported on demand."""
    options: type
    """The planner options it uses beyond the shared ones, a dataclass with defaults and
    ``validate()``; an option of another architecture set away from its default is refused."""
    reranks: tuple[str, ...]
    """The ``--rerank`` values its planner implements."""
    capabilities: frozenset[str]
    """Extras other layers may ask for: ``sequential_reference`` (the bench's
    one-candidate-at-a-time sampler and forward floor apply)."""
    load: Callable[[str], Any]
    """``load(path) -> model`` (eval mode), refusing another format with one line."""
    save: Callable[..., None]
    """``save(model, path, train_meta, dataset_sha256)``: an atomic, canonical checkpoint."""
    build_planner: Callable[..., Any]
    """``build_planner(model, shared, options, critic=None, oracle_pieces=False)``: the
    planner (``shared``: the ``PlannerOptions`` fields as a dict; ``options``: an instance
    of ``options``)."""
    train: Callable[..., Any]
    """``train(cfg, arrays, meta, horizon, device, start, hooks) -> TrainedModel``
    (``planning.denoiser_training``: the config, the loop's hooks, the result)."""
    check_data: Callable[[dict, dict, str], None]
    """``check_data(arrays, meta, path)``: refuse, before any run is registered, a dataset
    that lacks what ``train`` needs (``game.dataset.DatasetError``)."""
