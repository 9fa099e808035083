"""``difftetris bench``: how fast is one planning step, and where does its time go.

On a fixed set of realistic states (boards from seeded expert play, taken at
several stack heights) it times, in one process and interleaved state by state
(the order of the methods rotates, so load drift hits every method alike):

* ``batched_ms``: ``DiffusionPlanner.plan``, exactly the code ``eval`` runs, with
  ``start_episode(seed, i)`` before state ``i`` so every decision is reproducible;
* ``sequential_ms``: the same sampler run the paper's way, one candidate at a time
  (K x H forward passes of batch 1, the condition token recomputed in every pass,
  as the original code rebuilt everything per call), then scored one candidate at
  a time: a reference kept only for this comparison;
* ``forward_ms``: the bare denoiser floor of the batched design: the board CNN
  once and H passes on a batch of K (``none``: S passes), tokens shaped like each
  step, under ``torch.inference_mode``, nothing else;
* ``speedup = sequential_ms / batched_ms`` and ``overhead = batched_ms / forward_ms``;
* a ``breakdown`` of ``batched_ms`` into forward (the model's own calls), masks
  (``tetris.valid_mask_rows``), simulation (``tetris.place_rows``), scoring
  (rollout score, critic, rerank) and bookkeeping (everything else: row
  de-duplication, tensor conversion, sampling). It comes from a separate,
  instrumented run of the same decisions (timing shims wrapped around those
  functions for the duration of one call, then removed), and is scaled so its
  parts add up to ``batched_ms``.

The ms figures are medians over decisions (the breakdown: the instrumented run's
mean shares times ``batched_ms``). ``decisions_digest`` hashes the batched
planner's (action, chosen) on every state: with the same checkpoint and options
it must not change when the planner only gets faster (fp32 eager is the
reference). Timings on a shared machine are noisy; compare only numbers measured
in the same run, on the same machine.

``--precision bf16`` and ``--compile`` time the planner's optional fast modes
(``DenoiserRunner``): ``batched_ms`` and ``forward_ms`` are then measured in that
mode (the sequential reference stays the paper's fp32 eager way), ``compile_s`` is the
planner's construction time (graphs compiled there, never inside a timed decision),
``compiled`` says whether the compiled graphs actually ran (False after a fallback),
and ``fp32_agreement`` is the share of states whose chosen action equals the fp32
eager planner's (an untimed extra run): their ``decisions_digest`` differs from the
fp32 one by design, and this says by how much.
"""

from __future__ import annotations

import contextlib
import functools
import hashlib
import json
import math
import os
import sys
import time
from collections.abc import Callable, Iterator, Mapping, Sequence
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from ..errors import UserError
from ..game import engine as T
from ..game.expert import expert_scores
from ..planning import diffusion as D
from ..planning.base import Decision, PlannerOptions, PlanState, decision_regret
from ..planning.denoiser import (
    ROT_MASK,
    X_MASK,
    DenoiserConfig,
    PlanDenoiser,
    load_denoiser,
)
from ..planning.inference import PRECISIONS

CONSTRAINTS = ("mask", "none")
BENCH_PRECISIONS = PRECISIONS
"""``--precision`` choices (the planner's, from ``denoiser.PRECISIONS``)."""
RERANKS = ("heuristic", "dqn", "hybrid")
PAPER_GRID: tuple[tuple[int, int], ...] = tuple((k, h) for h in (8, 4) for k in (16, 32, 64))
"""The paper's K x H grid: K 16/32/64 at H 8 and 4."""
HEIGHT_BINS: tuple[tuple[int, int], ...] = ((0, 4), (5, 8), (9, 12))
"""Max column height ranges of the bench states (low, middle and high stacks)."""
BREAKDOWN_KEYS = ("forward", "masks", "simulation", "scoring", "bookkeeping")


@dataclass
class BenchConfig(PlannerOptions):
    """Every option of ``difftetris bench``: the planner's (``PlannerOptions``, with the
    paper's H=8 as the default horizon) and these."""

    H: int = 8
    decisions: int = 50
    sequential_decisions: int = 5
    sequential: bool = True
    threads: int = 1
    seed: int = 0
    warmup: int = 2
    denoiser: str | None = None
    dqn: str | None = None


class BenchSkip(Exception):
    """A configuration that cannot be measured here (e.g. no critic available)."""


def _note(msg: str) -> None:
    print(msg, file=sys.stderr, flush=True)


# ============================================================================ models
def load_bench_denoiser(path: str | None) -> tuple[PlanDenoiser, str]:
    """The denoiser to time and where it came from.

    ``path`` given: that checkpoint (a bad one is a ``UserError``). Otherwise the
    shipped checkpoint, or, when there is none yet, a randomly initialised
    ``PlanDenoiser(DenoiserConfig())`` (seed 0) with a note on stderr: its timing
    is the same architecture's, but a trained, peaked model shares more token
    rows between candidates, which the planner de-duplicates.
    """
    if path is not None:
        model, _ = load_denoiser(path)
        return model.eval(), str(path)
    from ..weights import default_denoiser_path

    default = Path(default_denoiser_path())
    if default.is_file():
        model, _ = load_denoiser(default)
        return model.eval(), str(default)
    _note(f"note: no shipped denoiser at {default}; timing a randomly initialised "
          "PlanDenoiser(DenoiserConfig()) (seed 0). Pass --denoiser PATH to time a trained one.")
    torch.manual_seed(0)
    return PlanDenoiser(DenoiserConfig()).eval(), "random-init"


def load_bench_critic(path: str | None) -> tuple[Any, str]:
    """The critic for ``--rerank dqn|hybrid``: ``(DQNCritic, source)``.

    ``path`` given: ``load_dqn(path)``. Otherwise the shipped checkpoint, else a
    randomly initialised ``QNetwork(DQNConfig())`` (seed 0) with a note. Raises
    ``BenchSkip`` when the critic module (or its network) does not exist yet.
    """
    try:
        from ..planning import critic as Q
    except ModuleNotFoundError as exc:
        if exc.name != f"{__package__}.dqn":
            raise
        raise BenchSkip("the critic module difftetris_cli/dqn.py does not exist yet") from None
    if path is not None:
        return Q.DQNCritic(Q.load_dqn(path)), str(path)
    from ..weights import default_dqn_path

    default = Path(default_dqn_path())
    if default.is_file():
        return Q.DQNCritic(Q.load_dqn(default)), str(default)
    if not (hasattr(Q, "QNetwork") and hasattr(Q, "DQNConfig")):
        raise BenchSkip("no critic checkpoint and dqn.py has no QNetwork/DQNConfig")
    _note(f"note: no shipped critic at {default}; timing a randomly initialised "
          "QNetwork(DQNConfig()) (seed 0). Pass --dqn PATH to time a trained one.")
    torch.manual_seed(0)
    return Q.DQNCritic(Q.QNetwork(Q.DQNConfig()).eval()), "random-init"


# ============================================================================ states
def max_height(rows: np.ndarray) -> int:
    """Largest column height of one ``(1, 20)`` board."""
    return int(T.column_heights_rows(rows).max())


def realistic_states(n: int, seed: int = 0,
                     bins: Sequence[tuple[int, int]] = HEIGHT_BINS) -> list[PlanState]:
    """``n`` deterministic states from expert play, spread over stack-height ``bins``.

    The section-2 expert plays episodes of run seed ``seed`` (at most 300
    placements each); episode ``e`` takes a random feasible move with probability
    ``(0, 0.1, 0.2)[e % 3]`` (a seeded generator), so that middle and high stacks
    occur too. From the 5th placement on, every 3rd state is filed by its max
    column height. The result interleaves the bins (low, middle, high, low, ...),
    so any prefix covers every height; a bin that stays short is filled from the
    others. Cached per process (the states are never modified).
    """
    return list(_realistic_states(int(n), int(seed), tuple(tuple(b) for b in bins)))


@functools.lru_cache(maxsize=8)
def _realistic_states(n: int, seed: int, bins: tuple[tuple[int, int], ...],
                      stride: int = 3, max_episodes: int = 60) -> tuple[PlanState, ...]:
    quota = math.ceil(n / len(bins))
    found: list[list[PlanState]] = [[] for _ in bins]

    def full() -> bool:
        return all(len(f) >= quota for f in found)

    for episode in range(max_episodes):
        if full():
            break
        eps = (0.0, 0.1, 0.2)[episode % 3]
        game = T.TetrisGame(seed, episode, max_steps=300)
        rng = np.random.default_rng([seed, episode, 0xBE7C])
        while not game.done and not full():
            if game.steps >= 5 and game.steps % stride == 0:
                h = max_height(game.rows)
                for b, (lo, hi) in enumerate(bins):
                    if lo <= h <= hi and len(found[b]) < quota:
                        found[b].append(PlanState(game.rows.copy(), game.piece,
                                                  game.next_piece))
            if rng.random() < eps:
                action = int(rng.choice(np.flatnonzero(game.valid_actions())))
            else:
                action = expert_scores(game.rows, game.piece, game.next_piece,
                                       "heuristic", T.DEFAULT_DEATH_PENALTY).action
            game.step(action)
    out: list[PlanState] = []
    for i in range(max(len(f) for f in found)):
        out.extend(f[i] for f in found if i < len(f))
    if not out:
        raise RuntimeError("expert play produced no bench states")
    while len(out) < n:  # a short bin: repeat the set (still deterministic)
        out.extend(out[: n - len(out)])
    return tuple(out[:n])


# ============================================================================ sequential reference
class SequentialReference:
    """The paper's sampler, one candidate at a time (a reference for ``bench`` only).

    For each candidate k and each horizon step h: one forward pass of batch 1 that
    rebuilds the board tensor and the condition token (as the original code did),
    its logits masked with that candidate's own board, a sample, a batch-1
    simulation. Candidates are then scored one at a time (rollout score, critic)
    and reranked with ``diffusion.rerank``. Under ``--constraint none`` each
    candidate is decoded by MaskGIT on its own (S passes of batch 1) and
    simulated on its own. The decisions are not those of the batched planner
    (the random draws differ); only the cost is compared.
    """

    def __init__(self, model: PlanDenoiser, K: int, H: int, S: int = 8, tau: float = 1.0,
                 constraint: str = "mask", rerank: str = "heuristic", alpha: float = 0.05,
                 death_penalty: float = T.DEFAULT_DEATH_PENALTY, critic=None):
        self.model = model.eval()
        self.K, self.H, self.S, self.tau = K, H, S, tau
        self.constraint, self.rerank_mode, self.alpha = constraint, rerank, alpha
        self.death_penalty, self.critic = death_penalty, critic
        self.rng = np.random.default_rng(0)

    def start_episode(self, seed: int, episode: int) -> None:
        self.rng = np.random.default_rng([int(seed), int(episode), 0x5E9])

    @torch.inference_mode()
    def _pass(self, state: PlanState, actions: np.ndarray, known: np.ndarray,
              position: int | None) -> tuple[np.ndarray, np.ndarray]:
        """One batch-1 forward pass, everything rebuilt: ``(1,4)``/``(1,10)`` logits at
        ``position``, or ``(1,H,4)``/``(1,H,10)`` at every position."""
        board = torch.from_numpy(T.unpack_rows(state.rows).astype(np.float32))
        cond = self.model.condition(board, torch.tensor([state.piece]),
                                    torch.tensor([state.next_piece]))
        rot = torch.from_numpy(np.where(known, actions // 10, ROT_MASK)[None])
        xs = torch.from_numpy(np.where(known, actions % 10, X_MASK)[None])
        z = self.model.encode(cond, rot, xs)
        if position is not None:
            z = z[:, position]
        return self.model.rot_head(z).numpy(), self.model.x_head(z).numpy()

    def sample_masked(self, state: PlanState, pieces: np.ndarray) -> D.Candidates:
        """K candidates, each sampled alone with the feasibility mask of its own board."""
        K, H = self.K, self.H
        actions = np.zeros((K, H), dtype=np.int64)
        rows = np.repeat(state.rows, K, axis=0)
        lines = np.zeros(K, dtype=np.int64)
        dead = np.zeros(K, dtype=bool)
        masked_sum, masked_n = 0, 0
        for k in range(K):
            board = state.rows.copy()
            known = np.zeros(H, dtype=bool)
            for h in range(H):
                feas = T.valid_mask_rows(board, pieces[h:h + 1])  # (1, 40)
                if not feas.any():
                    dead[k] = True
                    break
                l_rot, l_x = self._pass(state, actions[k], known, position=h)
                joint = (l_rot[:, :, None] + l_x[:, None, :]).reshape(1, T.N_ACTIONS) / self.tau
                joint = np.where(feas, joint, D.NEG)
                masked_sum += int((~feas).sum())
                masked_n += feas.size
                a = D.sample_categorical(joint, self.rng.random(1))
                board, n_lines, over = T.place_rows(board, pieces[h:h + 1], a)
                actions[k, h] = a[0]
                known[h] = True
                lines[k] += int(n_lines[0])
                if over[0]:
                    dead[k] = True
                    break
            else:
                dead[k] = not T.valid_mask_rows(board, pieces[H:H + 1]).any()
            rows[k] = board[0]
        return D.Candidates(actions, rows, lines, dead, np.ones(K, dtype=bool), pieces,
                            masked_sum / masked_n if masked_n else 0.0)

    def sample_maskgit(self, state: PlanState, pieces: np.ndarray) -> D.Candidates:
        """K candidates, each decoded by MaskGIT alone and simulated alone."""
        K, H = self.K, self.H
        parts = []
        for _ in range(K):
            actions = np.zeros(H, dtype=np.int64)
            known = np.zeros(H, dtype=bool)
            for n_masked in D.maskgit_schedule(H, self.S):
                if known.all():
                    break
                l_rot, l_x = self._pass(state, actions, known, position=None)
                lr = D.log_softmax_np(l_rot[0] / self.tau)
                lx = D.log_softmax_np(l_x[0] / self.tau)
                r = D.sample_categorical(lr, self.rng.random(H))
                x = D.sample_categorical(lx, self.rng.random(H))
                conf = np.where(known, np.inf, lr[np.arange(H), r] + lx[np.arange(H), x])
                stay = np.zeros(H, dtype=bool)
                stay[np.argsort(conf, kind="stable")[:n_masked]] = True
                newly = ~known & ~stay
                actions = np.where(newly, r * 10 + x, actions)
                known |= newly
            parts.append(D.simulate(state, actions[None], pieces))
        return D.Candidates(
            np.concatenate([c.actions for c in parts]), np.concatenate([c.rows for c in parts]),
            np.concatenate([c.lines for c in parts]), np.concatenate([c.dead for c in parts]),
            np.concatenate([c.usable for c in parts]), pieces, 0.0)

    def plan(self, state: PlanState) -> Decision:
        t0 = time.perf_counter()
        pieces = np.concatenate([[state.piece, state.next_piece],
                                 self.rng.integers(T.N_PIECES, size=self.H)]).astype(np.int64)
        if self.constraint == "mask":
            cands = self.sample_masked(state, pieces)
        else:
            cands = self.sample_maskgit(state, pieces)
        rollout = np.array([D.rollout_scores(_one(cands, k), self.death_penalty)[0]
                            for k in range(self.K)])
        dqn = None
        if self.critic is not None:
            values = np.array([
                self.critic.values(cands.rows[k:k + 1], pieces[self.H:self.H + 1],
                                   pieces[self.H + 1:self.H + 2])[0] for k in range(self.K)])
            dqn = np.where(cands.usable, values.astype(np.float64), -np.inf)
        chosen = D.rerank(rollout, dqn, cands, self.rerank_mode, self.alpha)
        scores = rollout.astype(np.float32)
        return Decision(
            action=int(cands.actions[chosen, 0]), chosen=chosen,
            n_usable=int(cands.usable.sum()), masked_fraction=cands.masked_fraction,
            rollout_scores=scores, dqn_values=None if dqn is None else dqn.astype(np.float32),
            regret=decision_regret(scores, chosen),
            latency_ms=(time.perf_counter() - t0) * 1e3)


def _one(c: D.Candidates, k: int) -> D.Candidates:
    s = slice(k, k + 1)
    return D.Candidates(c.actions[s], c.rows[s], c.lines[s], c.dead[s], c.usable[s], c.pieces,
                        c.masked_fraction)


# ============================================================================ forward floor
def floor_tokens(K: int, H: int, constraint: str, S: int,
                 rng: np.random.Generator) -> list[tuple[torch.Tensor, torch.Tensor, int | None]]:
    """The token batches of one decision's passes: ``(rot (K,H), x (K,H), position)``.

    ``mask``: step h has h known (random) placements, the rest [MASK]. ``none``: each
    MaskGIT step has as many known positions as the cosine schedule leaves.
    """
    out = []
    if constraint == "mask":
        plan = [(h, h) for h in range(H)]
    else:
        masked, plan = H, []
        for n_masked in D.maskgit_schedule(H, S):
            if masked == 0:
                break
            plan.append((H - masked, None))
            masked = n_masked
    for n_known, position in plan:
        known = np.zeros((K, H), dtype=bool)
        known[:, :n_known] = True
        rot = np.where(known, rng.integers(4, size=(K, H)), ROT_MASK)
        xs = np.where(known, rng.integers(10, size=(K, H)), X_MASK)
        out.append((torch.from_numpy(rot), torch.from_numpy(xs), position))
    return out


@torch.inference_mode()
def forward_floor_ms(runner: D.DenoiserRunner | PlanDenoiser, state: PlanState,
                     tokens: list[tuple[torch.Tensor, torch.Tensor, int | None]]) -> float:
    """ms of the bare passes of one decision: the condition once, then every token batch
    through the runner's forward (encode and both heads, at ``position`` when given).

    ``runner`` is the planner's ``DenoiserRunner``, so the floor is measured in the
    planner's own mode (precision, compiled or not); a bare model means fp32 eager.
    """
    if isinstance(runner, PlanDenoiser):
        runner = D.DenoiserRunner(runner)
    t0 = time.perf_counter()
    cond = runner.condition(state.rows, state.piece, state.next_piece)
    for rot, xs, position in tokens:
        runner.forward(cond, rot, xs, position)
    return (time.perf_counter() - t0) * 1e3


# ============================================================================ breakdown shims
class _Clock:
    """Exclusive time per category: a call inside an already-timed call counts for the
    outer one (the critic's own feasibility mask is scoring, not masks)."""

    def __init__(self) -> None:
        self.totals = dict.fromkeys(BREAKDOWN_KEYS[:-1], 0.0)
        self.detail: dict[str, float] = {"sampling": 0.0, "runner_logits": 0.0,
                                         "condition": 0.0}
        self.depth = 0

    def wrap(self, fn: Callable, category: str, name: str | None = None) -> Callable:
        """Time ``fn`` into ``category`` (and into ``detail[name]`` when given)."""
        if name is not None:
            self.detail.setdefault(name, 0.0)

        def timed(*args, **kwargs):
            if self.depth:
                return fn(*args, **kwargs)
            self.depth += 1
            t0 = time.perf_counter()
            try:
                return fn(*args, **kwargs)
            finally:
                dt = time.perf_counter() - t0
                self.totals[category] += dt
                if name is not None:
                    self.detail[name] += dt
                self.depth -= 1
        return timed

    def wrap_detail(self, fn: Callable, name: str) -> Callable:
        """Inclusive time of ``fn``, kept apart from the categories."""
        def timed(*args, **kwargs):
            t0 = time.perf_counter()
            try:
                return fn(*args, **kwargs)
            finally:
                self.detail[name] += time.perf_counter() - t0
        return timed


MODULE_SHIMS: tuple[tuple[Any, str, str], ...] = (
    (T, "valid_mask_rows", "masks"),
    (D, "valid_mask_rows", "masks"),
    (T, "place_rows", "simulation"),
    (D, "place_rows", "simulation"),
    (D, "rollout_scores", "scoring"),
    (D, "rerank", "scoring"),
)
"""Module-level functions timed for the breakdown, ``(module, name, category)``.

Names a module lacks are skipped, so ``diffusion.py`` may import them directly or
not at all. A planner that moves masks or simulation into new functions should
add their names here, or that time lands in bookkeeping."""
RUNNER_SHIMS = ("condition", "forward")
"""Methods of the planner's ``DenoiserRunner`` timed as forward: every model call of a
decision goes through them, eager or compiled. (Shims inside the model would make
dynamo's guards fail and recompile a compiled model in the middle of the bench.)"""
MODEL_SHIMS = ("condition", "encode")
"""Methods of the model timed as forward (plus both heads' ``forward``) for a planner
without a runner."""


@contextlib.contextmanager
def breakdown_shims(planner: D.DiffusionPlanner, clock: _Clock) -> Iterator[None]:
    """Wrap the functions ``planner.plan`` uses with timers; restore them on exit.

    Module functions (``MODULE_SHIMS``) are replaced on their module; the model's
    methods and the critic's ``values`` get instance attributes, deleted on exit.
    """
    saved: list[tuple[Any, str, Any]] = []
    instance: list[tuple[Any, str]] = []

    def patch(obj: Any, name: str, new: Callable[[Callable], Callable]) -> None:
        if callable(getattr(obj, name, None)):
            saved.append((obj, name, getattr(obj, name)))
            setattr(obj, name, new(getattr(obj, name)))

    def patch_instance(obj: Any, name: str, category: str, detail: str | None = None) -> None:
        if obj is not None and callable(getattr(obj, name, None)):
            object.__setattr__(obj, name, clock.wrap(getattr(obj, name), category, detail))
            instance.append((obj, name))

    runner = getattr(planner, "runner", None)
    model = getattr(runner, "model", None) or planner.model
    try:
        for module, name, category in MODULE_SHIMS:
            patch(module, name, lambda fn, c=category: clock.wrap(fn, c))
        patch(D, "sample_categorical", lambda fn: clock.wrap_detail(fn, "sampling"))
        # the samplers call unique_logits (logits is a thin wrapper of it: not wrapped too)
        patch(D.DenoiserRunner, "unique_logits",
              lambda fn: clock.wrap_detail(fn, "runner_logits"))
        if all(callable(getattr(runner, name, None)) for name in RUNNER_SHIMS):
            for name in RUNNER_SHIMS:
                patch_instance(runner, name, "forward", name if name == "condition" else None)
        else:
            for name in MODEL_SHIMS:
                patch_instance(model, name, "forward", name if name == "condition" else None)
            patch_instance(getattr(model, "rot_head", None), "forward", "forward")
            patch_instance(getattr(model, "x_head", None), "forward", "forward")
        patch_instance(planner.critic, "values", "scoring")
        yield
    finally:
        for obj, name in reversed(instance):
            object.__delattr__(obj, name)
        for obj, name, old in reversed(saved):
            setattr(obj, name, old)


# ============================================================================ the bench
def _median(values: Sequence[float]) -> float | None:
    return float(np.median(values)) if len(values) else None


def _round(v: float | None, nd: int = 3) -> float | None:
    return None if v is None else round(float(v), nd)


def _spread(n: int, m: int) -> set[int]:
    """``m`` state indices spread evenly over ``range(n)`` (every height bin is hit)."""
    if m <= 0:
        return set()
    return {int(i) for i in np.linspace(0, n - 1, num=min(m, n)).round()}


def run_bench(cfg: BenchConfig, model: PlanDenoiser | None = None, critic: Any = None,
              states: list[PlanState] | None = None, source: str | None = None,
              critic_source: str | None = None,
              progress: Callable[[str], None] | None = _note) -> dict[str, Any]:
    """Measure one configuration; the result is the ``--json`` record (see module doc).

    ``model``/``critic``/``states`` may be passed in to share them across a grid.
    """
    if model is None:
        model, source = load_bench_denoiser(cfg.denoiser)
    if cfg.H > model.cfg.horizon:
        raise UserError(f"--H {cfg.H} exceeds the denoiser's trained horizon "
                        f"{model.cfg.horizon}; use --H {model.cfg.horizon} or less")
    if cfg.rerank != "heuristic" and critic is None:
        critic, critic_source = load_bench_critic(cfg.dqn)
    if cfg.rerank == "heuristic":
        critic, critic_source = None, None
    if states is None:
        states = realistic_states(cfg.decisions, cfg.seed)
    states = states[: cfg.decisions]
    old_threads = torch.get_num_threads()
    torch.set_num_threads(cfg.threads)
    try:
        return _measure(cfg, model, critic, states, source, critic_source, progress)
    finally:
        torch.set_num_threads(old_threads)


def _measure(cfg: BenchConfig, model: PlanDenoiser, critic: Any, states: list[PlanState],
             source: str | None, critic_source: str | None,
             progress: Callable[[str], None] | None) -> dict[str, Any]:
    def make_planner(precision: str, compile: bool) -> D.DiffusionPlanner:
        options = {**cfg.planner_options(), "precision": precision, "compile": compile}
        return D.DiffusionPlanner(model, critic=critic, **options)

    fast_mode = cfg.precision != "fp32" or cfg.compile
    t_build = time.perf_counter()
    planner = make_planner(cfg.precision, cfg.compile)
    planner.prepare()  # compiles here (never timed below)
    build_s = time.perf_counter() - t_build
    reference = SequentialReference(model, cfg.K, cfg.H, cfg.S, cfg.tau, cfg.constraint,
                                    cfg.rerank, cfg.alpha, cfg.death_penalty, critic)
    token_rng = np.random.default_rng([cfg.seed, 0xF10])
    tokens = [floor_tokens(cfg.K, cfg.H, cfg.constraint, cfg.S, token_rng)
              for _ in range(min(len(states), 8))]
    n = len(states)
    seq_idx = _spread(n, cfg.sequential_decisions) if cfg.sequential else set()
    label = f"K={cfg.K} H={cfg.H} {cfg.constraint}/{cfg.rerank}"
    if fast_mode:
        label += f" {cfg.precision}{' compiled' if cfg.compile else ''}"

    for i in range(min(cfg.warmup, n)):  # first calls allocate; never timed
        planner.start_episode(cfg.seed, i)
        planner.plan(states[i])
        forward_floor_ms(planner.runner, states[i], tokens[i % len(tokens)])
        if seq_idx:
            reference._pass(states[i], np.zeros(cfg.H, np.int64), np.zeros(cfg.H, bool), 0)

    batched: list[float] = []
    sequential: list[float] = []
    forward: list[float] = []
    parts = {k: 0.0 for k in BREAKDOWN_KEYS}
    detail = {"sampling": 0.0, "runner_overhead": 0.0}
    unique_rows, passes, mismatches = 0, 0, 0
    actions: dict[int, int] = {}
    chosen: dict[int, tuple[int, int]] = {}

    def run_batched(i: int) -> None:
        planner.start_episode(cfg.seed, i)
        c0, r0 = planner.runner.forward_calls, planner.runner.forward_rows
        t0 = time.perf_counter()
        d = planner.plan(states[i])
        batched.append((time.perf_counter() - t0) * 1e3)
        nonlocal unique_rows, passes
        passes += planner.runner.forward_calls - c0
        unique_rows += planner.runner.forward_rows - r0
        actions.setdefault(i, d.action)
        chosen.setdefault(i, (d.action, d.chosen))

    def run_instrumented(i: int) -> None:
        nonlocal mismatches
        clock = _Clock()
        planner.start_episode(cfg.seed, i)
        with breakdown_shims(planner, clock):
            t0 = time.perf_counter()
            d = planner.plan(states[i])
            total = time.perf_counter() - t0
        if actions.setdefault(i, d.action) != d.action:
            mismatches += 1
        for k, v in clock.totals.items():
            parts[k] += v * 1e3
        parts["bookkeeping"] += (total - sum(clock.totals.values())) * 1e3
        detail["sampling"] += clock.detail["sampling"] * 1e3
        inner = clock.detail["runner_logits"] - _forward_inside_logits(clock)
        detail["runner_overhead"] += max(inner, 0.0) * 1e3

    def run_forward(i: int) -> None:
        forward.append(forward_floor_ms(planner.runner, states[i], tokens[i % len(tokens)]))

    def run_sequential(i: int) -> None:
        reference.start_episode(cfg.seed, i)
        t0 = time.perf_counter()
        d = reference.plan(states[i])
        sequential.append((time.perf_counter() - t0) * 1e3)
        feasible = T.valid_mask_rows(states[i].rows, np.array([states[i].piece]))[0]
        if cfg.constraint == "mask" and not feasible[d.action]:  # `none` may fail to act
            raise RuntimeError("sequential reference chose an infeasible action")

    t_start = time.perf_counter()
    for i in range(n):
        methods: list[Callable[[int], None]] = [run_batched, run_instrumented, run_forward]
        if i in seq_idx:
            methods.append(run_sequential)
        shift = i % len(methods)
        for fn in methods[shift:] + methods[:shift]:
            fn(i)
        if progress is not None and (i + 1) % 10 == 0 and i + 1 < n:
            progress(f"bench {label}: {i + 1}/{n} states ({time.perf_counter() - t_start:.0f} s)")
    if mismatches:
        _note(f"warning: {mismatches} instrumented decisions differ from the plain ones")
    agreement = None
    if fast_mode:  # untimed: the fp32 eager reference's decisions on the same states
        exact = make_planner("fp32", False)
        same = 0
        for i in range(n):
            exact.start_episode(cfg.seed, i)
            same += int(exact.plan(states[i]).action == chosen[i][0])
        agreement = same / n

    batched_ms = _median(batched)
    sequential_ms = _median(sequential)
    forward_ms = _median(forward)
    total_parts = sum(parts.values())
    scale = batched_ms / total_parts if total_parts > 0 else 0.0
    breakdown = {k: _round(v * scale) for k, v in parts.items()}
    result: dict[str, Any] = {
        "K": cfg.K, "H": cfg.H, "constraint": cfg.constraint, "rerank": cfg.rerank,
        "batched_ms": _round(batched_ms), "sequential_ms": _round(sequential_ms),
        "forward_ms": _round(forward_ms),
        "speedup": _round(sequential_ms / batched_ms if sequential_ms and batched_ms else None, 2),
        "overhead": _round(batched_ms / forward_ms if forward_ms else None, 2),
        "breakdown": breakdown,
        "breakdown_detail": {
            "sampling": _round(detail["sampling"] * scale),
            "runner_overhead": _round(detail["runner_overhead"] * scale),
            "unique_rows_per_pass": _round(unique_rows / passes if passes else None, 1),
        },
        "decisions": n, "sequential_decisions": len(sequential),
        "decisions_digest": hashlib.sha256(
            json.dumps([chosen[i] for i in range(n)]).encode()).hexdigest()[:16],
        "precision": cfg.precision, "compile": cfg.compile,
        "compiled": planner.runner.compiled,
        "compile_s": _round(build_s if cfg.compile else 0.0, 1),
        "fp32_agreement": _round(agreement, 3),
        "batched_p90_ms": _round(float(np.percentile(batched, 90))),
        "row_hours": _round(estimate_table_hours({"row": batched_ms}, workers=2), 2),
        "S": cfg.S, "threads": cfg.threads, "torch": torch.__version__,
        "cpu_count": os.cpu_count(), "denoiser": source, "critic": critic_source,
    }
    if progress is not None:
        progress(f"bench {label}: batched {result['batched_ms']} ms, forward "
                 f"{result['forward_ms']} ms, sequential {result['sequential_ms']} ms")
    return result


def _forward_inside_logits(clock: _Clock) -> float:
    """Model time spent inside ``DenoiserRunner.logits`` (all of it but the condition)."""
    return clock.totals["forward"] - clock.detail.get("condition", 0.0)


def run_grid(cfg: BenchConfig, grid: Sequence[tuple[int, int]] = PAPER_GRID,
             progress: Callable[[str], None] | None = _note) -> list[dict[str, Any]]:
    """``run_bench`` over a K x H grid, sharing the model, the critic and the states.

    Configurations whose H exceeds the denoiser's horizon are skipped with a note.
    """
    model, source = load_bench_denoiser(cfg.denoiser)
    critic, critic_source = (None, None)
    if cfg.rerank != "heuristic":
        critic, critic_source = load_bench_critic(cfg.dqn)
    states = realistic_states(cfg.decisions, cfg.seed)
    out = []
    for K, H in grid:
        if H > model.cfg.horizon:
            _note(f"note: skipping K={K} H={H}: above the denoiser's horizon "
                  f"{model.cfg.horizon}")
            continue
        one = BenchConfig(**{**asdict(cfg), "K": K, "H": H})
        out.append(run_bench(one, model, critic, states, source, critic_source, progress))
    return out


def skipped_record(cfg: BenchConfig, reason: str) -> dict[str, Any]:
    """The ``--json`` record of a configuration that could not be measured."""
    rec: dict[str, Any] = {"K": cfg.K, "H": cfg.H, "constraint": cfg.constraint,
                           "rerank": cfg.rerank, "skipped": reason}
    for k in ("batched_ms", "sequential_ms", "forward_ms", "speedup", "overhead"):
        rec[k] = None
    rec["breakdown"] = dict.fromkeys(BREAKDOWN_KEYS)
    rec.update({"decisions": 0, "threads": cfg.threads, "torch": torch.__version__,
                "cpu_count": os.cpu_count()})
    return rec


# ============================================================================ estimates and output
def estimate_table_hours(ms_per_decision_by_row: Mapping[str, float] | Sequence[float],
                         episodes: int = 100, steps: int = 2000, workers: int = 2) -> float:
    """Wall hours of the table if every episode reaches the step cap (an upper bound).

    ``ms_per_decision_by_row``: ms per decision of each row (a mapping label -> ms, or a
    sequence). One decision per placement; ``workers`` processes of one thread each,
    assumed to run at the measured single-process speed.
    """
    values = (ms_per_decision_by_row.values() if isinstance(ms_per_decision_by_row, Mapping)
              else ms_per_decision_by_row)
    total_ms = sum(float(v) for v in values) * episodes * steps
    return total_ms / 1e3 / 3600 / max(1, workers)


def render_table(results: Sequence[dict[str, Any]]):
    """A Rich table of bench records (one row per configuration)."""
    from rich.table import Table

    def f(v: Any, nd: int = 1) -> str:
        return "-" if v is None else f"{v:.{nd}f}"

    table = Table(title="difftetris bench (median ms per decision)")
    for col in ("config", "batched", "sequential", "forward", "speedup", "overhead",
                "fwd", "masks", "sim", "score", "book", "row h"):
        table.add_column(col, justify="left" if col == "config" else "right")
    for r in results:
        name = f"K={r['K']} H={r['H']} {r['constraint']}/{r['rerank']}"
        if r.get("skipped"):
            table.add_row(name, *["-"] * 10, "skipped")
            continue
        b = r["breakdown"]
        table.add_row(name, f(r["batched_ms"]), f(r["sequential_ms"]), f(r["forward_ms"]),
                      f(r["speedup"]), f(r["overhead"], 2),
                      *(f(b[k]) for k in BREAKDOWN_KEYS), f(r.get("row_hours"), 2))
    return table


def dumps(record: Any) -> str:
    return json.dumps(record, sort_keys=False)
