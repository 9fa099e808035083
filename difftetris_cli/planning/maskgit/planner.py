"""The diffusion planner (DESIGN §5-6): K candidates in one batch, simulated, reranked.

Samplers:

* ``mask``: autoregressive over the horizon. At step h one forward pass for the
  batch, joint logits ``l_rot[h, r] + l_x[h, x]`` with the actions infeasible on
  each candidate's own simulated board pushed to ``-1e9`` (not -inf: a row with
  no legal move never becomes NaN), sample, simulate.
* ``none``: MaskGIT iterative parallel decoding over S steps with
  confidence-based re-masking on the cosine schedule; candidates may hold
  infeasible actions, which makes them unusable (rollout score -inf).

Inputs that are equal are computed once: the board CNN runs once per decision
(the condition token is broadcast over K), and rows of identical tokens (every
row at h = 0, then one per distinct prefix) share one forward pass.

Speed: rows are de-duplicated with one packed int64 key per row, and
``DenoiserRunner`` has optional fast modes (``precision="bf16"``, ``compile=True``)
that change float results and hence some decisions; the default, fp32 eager, is
the reference: it computes exactly what a plain implementation (``np.unique`` over
the rows, every position encoded) computes.

Sampling draws uniforms from the planner's own generator, seeded from
(run seed, episode), by inverse CDF in float64, so an episode's decisions are
identical in every process. Imagined pieces (after c and n) come from the same
generator and are shared by the K candidates of a decision.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass

import numpy as np

from ...errors import OptionError
from ...game import engine as T
from ...game import seeds
from ..base import Decision, PlanState, check_horizon, decision_regret, replayed_plan, zscore
from ..timing import NO_TIMER, NullTimer, StageTimer
from .inference import DenoiserRunner
from .model import PlanDenoiser

NEG = -1.0e9
"""Logit of an infeasible action (large negative rather than -inf)."""


@dataclass
class Candidates:
    """K simulated candidate plans of one decision."""

    actions: np.ndarray  # (K, H) action ids (under ``none`` some may be infeasible)
    rows: np.ndarray  # (K, 20) the board each candidate ends on (or died on)
    lines: np.ndarray  # (K,) lines cleared over its simulated placements
    dead: np.ndarray  # (K,) its imagined game ended (top-out / no feasible move)
    usable: np.ndarray  # (K,) it contains no infeasible action
    pieces: np.ndarray  # (H + 2,) pieces used: c, n, imagined...; [H], [H+1] follow the plan
    masked_fraction: float  # mean share of the 40 logits masked per sampling step


def sample_categorical(logits: np.ndarray, u: np.ndarray) -> np.ndarray:
    """Inverse-CDF sampling of each row of ``logits (B, n)`` with uniforms ``u (B,)``.

    Actions of probability exactly 0 (masked) are never returned.
    """
    z = logits.astype(np.float64)
    z = np.exp(z - z.max(axis=1, keepdims=True))
    cdf = np.cumsum(z, axis=1)
    target = u[:, None] * cdf[:, -1:]
    idx = (cdf <= target).sum(axis=1)
    return np.minimum(idx, logits.shape[1] - 1)


def log_softmax_np(logits: np.ndarray) -> np.ndarray:
    z = logits.astype(np.float64)
    m = z.max(axis=-1, keepdims=True)
    return z - m - np.log(np.exp(z - m).sum(axis=-1, keepdims=True))


def _imagined_pieces(state: PlanState, rng: np.random.Generator, horizon: int,
                     oracle: bool) -> np.ndarray:
    future = state.true_future(horizon) if oracle else rng.integers(T.N_PIECES, size=horizon)
    return np.concatenate([[state.piece, state.next_piece], future]).astype(np.int64)


def sample_masked(runner: DenoiserRunner, state: PlanState, K: int, H: int, tau: float,
                  rng: np.random.Generator, pieces: np.ndarray,
                  timer: NullTimer | StageTimer = NO_TIMER) -> Candidates:
    """Feasibility-masked autoregressive sampling of K plans, batched over K: each step
    masks the logits with the engine replay's masks, samples, and plays the samples."""
    cond = runner.condition(state.rows, state.piece, state.next_piece)
    plans = T.PlanReplay(state.rows, pieces, K, timer=timer)
    actions = np.zeros((K, H), dtype=np.int64)
    masked_sum, masked_n = 0, 0
    known = np.zeros((K, H), dtype=bool)
    for h in range(H):
        live = plans.live()
        if live.size == 0:
            break
        f = plans.mask[live]
        l_rot, l_x, inverse = runner.unique_logits(cond, actions[live], known[live], position=h)
        joint = (l_rot[:, :, None] + l_x[:, None, :]).reshape(-1, T.N_ACTIONS) / tau
        joint = np.where(f, joint[inverse], NEG)
        masked_sum += int((~f).sum())
        masked_n += f.size
        with timer.detail("sampling"):
            a = sample_categorical(joint, rng.random(live.size))
        plans.play(live, a, checked=True)  # every sampled action is feasible
        actions[live, h] = a
        known[live, h] = True
    return Candidates(actions, plans.rows, plans.lines, plans.dead, plans.usable, pieces,
                      masked_sum / masked_n if masked_n else 0.0)


def maskgit_schedule(H: int, S: int) -> list[int]:
    """Positions still masked after each of the S steps (cosine), ending at 0."""
    out, masked = [], H
    for s in range(S):
        target = int(math.floor(H * math.cos(math.pi / 2 * (s + 1) / S)))
        target = 0 if s == S - 1 else min(target, max(masked - 1, 0))
        out.append(target)
        masked = target
    return out


def sample_maskgit(runner: DenoiserRunner, state: PlanState, K: int, H: int, S: int,
                   tau: float, rng: np.random.Generator,
                   timer: NullTimer | StageTimer = NO_TIMER) -> np.ndarray:
    """MaskGIT parallel decoding of K plans (no feasibility constraint), ``(K, H)`` ids."""
    cond = runner.condition(state.rows, state.piece, state.next_piece)
    actions = np.zeros((K, H), dtype=np.int64)
    known = np.zeros((K, H), dtype=bool)
    for n_masked in maskgit_schedule(H, S):
        if known.all():
            break
        l_rot, l_x, inverse = runner.unique_logits(cond, actions, known, position=None)
        lr = log_softmax_np(l_rot / tau)[inverse].reshape(K * H, 4)
        lx = log_softmax_np(l_x / tau)[inverse].reshape(K * H, 10)
        with timer.detail("sampling"):
            r = sample_categorical(lr, rng.random(K * H))
            x = sample_categorical(lx, rng.random(K * H))
        conf = (lr[np.arange(K * H), r] + lx[np.arange(K * H), x]).reshape(K, H)
        conf = np.where(known, np.inf, conf)
        order = np.argsort(conf, axis=1, kind="stable")  # least confident first
        stay = np.zeros((K, H), dtype=bool)
        np.put_along_axis(stay, order[:, :n_masked], True, axis=1)
        newly = ~known & ~stay
        actions = np.where(newly, (r * 10 + x).reshape(K, H), actions)
        known |= newly
    return actions


def simulate(state: PlanState, actions: np.ndarray, pieces: np.ndarray,
             timer: NullTimer | StageTimer = NO_TIMER) -> Candidates:
    """Play K given plans on copies of the board (``engine.replay_plans``); an infeasible
    action makes a plan unusable."""
    plans = T.replay_plans(state.rows, actions, pieces, timer=timer)
    return Candidates(actions, plans.rows, plans.lines, plans.dead, plans.usable, pieces, 0.0)


def rollout_scores(c: Candidates, death_penalty: float) -> np.ndarray:
    """Section-2 score of each candidate, ``-inf`` for unusable ones, ``(K,)`` float64."""
    v = T.heuristic_score_rows(c.rows, c.lines, c.dead, death_penalty)
    return np.where(c.usable, v, -np.inf)


def rerank(rollout: np.ndarray, dqn: np.ndarray | None, c: Candidates, mode: str,
           alpha: float) -> int:
    """k* = argmax of the rerank value, ties to the lowest index (DESIGN §6).

    Unusable candidates never win over a usable one. Under ``dqn`` an alive usable
    candidate always beats a dead one (the critic's value of a topped-out board is
    meaningless); with none alive, the rollout score decides. Under ``hybrid`` the
    critic is z-scored over the alive usable candidates (dead ones get z = 0, and
    the death penalty in their rollout score already ranks them last).
    """
    if mode == "heuristic":
        return int(np.argmax(rollout))
    alive = c.usable & ~c.dead & np.isfinite(dqn)
    if mode == "dqn":
        if alive.any():
            return int(np.argmax(np.where(alive, dqn, -np.inf)))
        return int(np.argmax(rollout))
    if mode == "hybrid":
        return int(np.argmax(rollout + alpha * zscore(dqn, alive)))
    raise ValueError(f"unknown rerank {mode!r}")


class DiffusionPlanner:
    """Sample K plans of horizon H, simulate, rerank, play the first action of the best."""

    def __init__(self, model: PlanDenoiser, K: int = 64, H: int = 4, S: int = 8,
                 tau: float = 1.0, constraint: str = "mask", rerank: str = "heuristic",
                 alpha: float = 0.05, death_penalty: float = T.DEFAULT_DEATH_PENALTY,
                 oracle_pieces: bool = False, critic=None, seed_salt: int = seeds.MASKGIT_PLANNER,
                 precision: str = "fp32", compile: bool = False):
        check_horizon(H, model.cfg.horizon)
        if rerank != "heuristic" and critic is None:
            raise OptionError("rerank", f"{rerank} needs a critic checkpoint")
        self.model = model.eval()
        self.runner = DenoiserRunner(self.model, precision=precision, compile=compile)
        self.K, self.H, self.S, self.tau = K, H, S, tau
        self.constraint, self.rerank_mode, self.alpha = constraint, rerank, alpha
        self.death_penalty, self.oracle = death_penalty, oracle_pieces
        self.critic = critic
        self.seed_salt = seed_salt
        self.rng = np.random.default_rng(0)
        self.timer: NullTimer | StageTimer = NO_TIMER
        """Stage timers of ``plan`` (``bench``'s breakdown); ``NO_TIMER`` times nothing."""

    def start_episode(self, seed: int, episode: int) -> None:
        self.rng = np.random.default_rng([int(seed), int(episode), self.seed_salt])

    def sample(self, state: PlanState) -> Candidates:
        pieces = _imagined_pieces(state, self.rng, self.H, self.oracle)
        timer = self.runner.timer = self.timer
        if self.constraint == "mask":
            return sample_masked(self.runner, state, self.K, self.H, self.tau, self.rng, pieces,
                                 timer)
        actions = sample_maskgit(self.runner, state, self.K, self.H, self.S, self.tau, self.rng,
                                 timer)
        return simulate(state, actions, pieces, timer)

    def prepare(self) -> None:
        """Compile the denoiser's graphs now (``compile=True``; else a no-op). ``plan``
        does it before its first decision (outside the decision's latency) and again
        if the torch thread count changes."""
        self.runner.ready(self.K, self.H, at_position=self.constraint == "mask")

    def plan(self, state: PlanState) -> Decision:
        self.prepare()
        t0 = time.perf_counter()
        cands = self.sample(state)
        with self.timer.stage("scoring"):
            rollout = rollout_scores(cands, self.death_penalty)
            dqn = None
            if self.critic is not None:
                K = self.K
                values = self.critic.values(cands.rows, np.full(K, cands.pieces[self.H]),
                                            np.full(K, cands.pieces[self.H + 1]))
                dqn = np.where(cands.usable, values.astype(np.float64), -np.inf)
            chosen = rerank(rollout, dqn, cands, self.rerank_mode, self.alpha)
        latency = (time.perf_counter() - t0) * 1e3
        return Decision(
            action=int(cands.actions[chosen, 0]), chosen=chosen,
            n_usable=int(cands.usable.sum()), masked_fraction=cands.masked_fraction,
            rollout_scores=rollout.astype(np.float32),
            dqn_values=None if dqn is None else dqn.astype(np.float32),
            regret=decision_regret(rollout.astype(np.float32), chosen), latency_ms=latency,
            plan=replayed_plan(state.rows, cands.actions[chosen], cands.pieces[:self.H + 1]),
        )
