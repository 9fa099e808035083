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
import json
import time
from collections.abc import Callable
from dataclasses import dataclass, fields
from typing import Any, Protocol, runtime_checkable

import numpy as np

from ..errors import OptionError, UserError
from ..game import engine as T
from ..game.expert import (
    DEFAULT_EXPERT_EVAL,
    eltetris_board_terms,
    expert_scores,
    placement_terms,
    tetris_params,
)
from ..game.score import expectimax_values
from .timing import NO_TIMER

CONSTRAINTS = ("mask", "none")
"""``--constraint``: ``mask`` masks infeasible actions' logits, so every sampled action is
legal; ``none`` samples without the mask (a plan may hold an infeasible action)."""

CRITIC_RERANKS = ("dqn", "hybrid", "mpc")
"""The ``--rerank`` values that need the critic (``--dqn``), whichever planner ranks."""


class PlanningError(UserError):
    """A planner or network that cannot be built or run as asked (one line for the user)."""


ROLLOUT_TAIL = "teacher"
SEARCH_TAIL = "search"
PREFIX_TAILS = (ROLLOUT_TAIL, SEARCH_TAIL)
"""The tails whose plan model decodes only the two known placements: the rollout's fixed
policy plays the rest, the search enumerates it."""
"""The tail played by the fixed rollout policy (``game.rollout``), not by the plan model."""


def decoded_horizon(H: int, tail: str | None = None) -> int:
    """The positions the plan model itself decodes for a plan of horizon ``H``: all H,
    but the two known placements only with the rollout and search tails
    (``PREFIX_TAILS``)."""
    return min(H, 2) if tail in PREFIX_TAILS else H


def check_horizon(H: int, trained: int, tail: str | None = None) -> None:
    """Refuse a plan horizon ``H`` above the plan model's trained horizon ``trained``
    (its ``cfg.horizon``: positions it has no embedding for) as an ``OptionError`` on
    ``H``. Every planner and the bench call this before sampling. Only what the model
    decodes counts (``decoded_horizon``): with the rollout and search tails any H is
    allowed (the search tail bounds its own, ``SEARCH_MAX_H``)."""
    if decoded_horizon(H, tail) > trained:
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


@dataclass(frozen=True)
class Plan:
    """The chosen plan of a decision: what the planner expected to play.

    ``actions[h]`` is the action it planned for piece ``pieces[h]`` (h = 0: the real
    current piece, h = 1: the real next piece, then the pieces it imagined), so
    ``actions[0]`` is the decision's played action. ``-1`` marks a position past the end
    of the imagined game (it topped out, or the piece after had no feasible action).
    Stored in the ``decisions.plan`` column as ``to_json()`` (docs/replay.md)."""

    actions: tuple[int, ...]
    pieces: tuple[int, ...]

    def __post_init__(self):
        if len(self.actions) != len(self.pieces) or not self.actions:
            raise ValueError(f"a plan needs one piece per action (got {len(self.actions)} "
                             f"actions, {len(self.pieces)} pieces)")

    def to_json(self) -> str:
        """The column's text: ``{"actions":[...],"pieces":[...]}`` (compact JSON)."""
        return json.dumps({"actions": [int(a) for a in self.actions],
                           "pieces": [int(p) for p in self.pieces]}, separators=(",", ":"))

    @classmethod
    def from_json(cls, text: str | bytes | None) -> Plan | None:
        """The plan of a ``decisions.plan`` value; None for NULL (older runs) or a value
        that is not a plan."""
        if text is None:
            return None
        try:
            obj = json.loads(text)
            return cls(tuple(int(a) for a in obj["actions"]),
                       tuple(int(p) for p in obj["pieces"]))
        except (TypeError, ValueError, KeyError):
            return None


def replayed_plan(rows: np.ndarray, actions: np.ndarray, pieces: np.ndarray) -> Plan:
    """The plan ``actions (H,)`` for ``pieces (H,)`` (a piece beyond them, if given, is
    the one after the plan), with -1 after the imagined game's end: the plan is played
    once on ``rows`` by the engine and the positions after its game ended are -1. An
    infeasible action (``--constraint none``) is kept: the plan stops there."""
    actions = np.asarray(actions, dtype=np.int64).reshape(1, -1)
    pieces = np.asarray(pieces, dtype=np.int64).reshape(-1)
    H = actions.shape[1]
    rep = T.replay_plans(np.asarray(rows, dtype=np.int32).reshape(1, T.ROWS), actions, pieces)
    out = actions[0].copy()
    if rep.dead[0]:
        out[int(rep.placements[0]):] = -1
    return Plan(tuple(int(a) for a in out), tuple(int(p) for p in pieces[:H]))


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
    plan: Plan | None = None
    """The chosen plan (``plan.actions[0] == action``); None where a planner has none."""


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
            plan=expert_plan(state.rows, state.piece, state.next_piece, choice.action,
                             self.evaluation, self.death_penalty),
        )


def expert_plan(rows: np.ndarray, piece: int, next_piece: int, action: int, evaluation: str,
                death_penalty: float) -> Plan:
    """The expert's plan behind first action ``action``: it, then the placement of the
    next piece its two-piece search valued best after it (ties to the lowest id; ``-1``
    where the first placement ends the game). Under ``tetris`` with the expectimax ply,
    the second placements are ranked by the ply over the plans of ``action`` alone.
    Recorded after the decision's latency is measured: it never changes a choice."""
    rows = np.asarray(rows, dtype=np.int32).reshape(1, T.ROWS)
    r1, l1, over1, t1 = placement_terms(rows, np.array([piece]), np.array([action]))
    second = -1
    seconds = (np.flatnonzero(T.valid_mask_rows(r1, np.array([next_piece]))[0])
               if not over1[0] else np.zeros(0, dtype=np.int64))
    if seconds.size:
        n2 = seconds.size
        r2, l2, over2, t2 = placement_terms(np.repeat(r1, n2, axis=0), np.full(n2, next_piece),
                                            seconds)
        if evaluation == "heuristic":
            v = T.heuristic_score_rows(r2, l1[0] + l2, over2, death_penalty)
        elif evaluation == "eltetris":
            v = t1[0] + t2 + eltetris_board_terms(r2) - death_penalty * over2
        else:  # tetris: the teacher's evaluation of the two-placement plans (and its ply)
            prefix = np.stack([np.full(n2, action), seconds], axis=1)
            v = expectimax_values(rows, prefix, np.array([piece, next_piece]), over2,
                                  death_penalty, tetris_params().expectimax_plans)
        second = int(seconds[int(np.argmax(v))])
    return Plan((int(action), second), (int(piece), int(next_piece)))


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
    """``build_planner(model, shared, options, critic=None, oracle_pieces=False[, value])``: the
    planner (``shared``: the ``PlannerOptions`` fields as a dict; ``options``: an instance
    of ``options``)."""
    train: Callable[..., Any]
    """``train(cfg, arrays, meta, horizon, device, start, hooks) -> TrainedModel``
    (``planning.denoiser_training``: the config, the loop's hooks, the result)."""
    check_data: Callable[[dict, dict, str], None]
    """``check_data(arrays, meta, path)``: refuse, before any run is registered, a dataset
    that lacks what ``train`` needs (``game.dataset.DatasetError``)."""
    value_reranks: tuple[str, ...] = ()
    """The reranks (of ``reranks``) whose leaf is the learned value of the future
    (``planning.value``): a run with one needs ``--value``, and ``build_planner`` gets
    the loaded model as ``value=``."""
