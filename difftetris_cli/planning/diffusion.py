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

Speed (issue 7): rows are de-duplicated with one packed int64 key per row, and
``DenoiserRunner`` has optional fast modes (``precision="bf16"``, ``compile=True``)
that change float results and hence some decisions; the default, fp32 eager, is
the reference and gives the same decisions as the plain implementation.

Sampling draws uniforms from the planner's own generator, seeded from
(run seed, episode), by inverse CDF in float64, so an episode's decisions are
identical in every process. Imagined pieces (after c and n) come from the same
generator and are shared by the K candidates of a decision.
"""

from __future__ import annotations

import math
import sys
import time
import weakref
from dataclasses import dataclass

import numpy as np
import torch
from torch import nn

from ..errors import UserError
from ..game import engine as T
from ..planning.base import Decision, PlanState, decision_regret
from ..planning.denoiser import ROT_MASK, X_MASK, PlanDenoiser, inference_model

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


KEY_BASE = T.N_ACTIONS + 1
"""Digits of a packed token row: 0 for [MASK], ``a + 1`` for a known action ``a``."""
MAX_KEY_H = int(math.floor(63 * math.log(2) / math.log(KEY_BASE)))
"""Longest row a packed int64 key holds (11); longer rows fall back to ``np.unique(axis=0)``."""
BUCKETS = (16, 32, 48, 64)
"""Batch sizes of the compiled graphs: a pass of n unique rows is padded up to the next
one (beyond the last, to a multiple of it), so four graphs serve every pass of K <= 64.
With the trained model the passes at K=64 hold 1, ~12, ~41 and then 59-64 unique rows;
against (16, 64) these buckets pad 13% fewer rows at H=4 and 5% fewer at H=8, and in one
process, interleaved, bf16+compile ran 17.0 vs 18.9 ms (H=4) and 53.7 vs 62.1 ms (H=8) per
decision, same actions, for about 4 s more compiling per graph pair."""
REFERENCE_ROWS = 8
"""Passes of at most this many unique rows run the fp32 eager reference in every mode
(step 0 of every decision has one row, step 1 about a dozen): there per-op costs
dominate, and on this CPU bf16 eager was slower than fp32 below about 12 rows
(1 row: 1.65 vs 1.17 ms; 8 rows: 2.24 vs 1.98 ms at H=4) and a compiled graph
saved nothing. It also makes the first action's distribution exactly fp32's."""


def bucket_size(n: int, buckets: tuple[int, ...] = BUCKETS) -> int:
    """The compiled batch size that holds ``n`` rows."""
    for b in buckets:
        if n <= b:
            return b
    return -(-n // buckets[-1]) * buckets[-1]


def _warn(message: str) -> None:
    print(f"Warning: {message}", file=sys.stderr, flush=True)


class _AtPosition(nn.Module):
    """Compiled-mode forward: logits at one action position (a tensor), ``(B,4)``, ``(B,10)``."""

    def __init__(self, net: PlanDenoiser):
        super().__init__()
        self.net = net

    def forward(self, cond, rot, xs, position):
        return self.net.heads(self.net.encode_at(cond, rot, xs, position, short=True))


class _AllPositions(nn.Module):
    """Compiled-mode forward: logits at every position, ``(B,H,4)``, ``(B,H,10)``."""

    def __init__(self, net: PlanDenoiser):
        super().__init__()
        self.net = net

    def forward(self, cond, rot, xs):
        return self.net.heads(self.net.encode(cond, rot, xs, short=True))


class DenoiserRunner:
    """The denoiser's forward passes for one decision (condition computed once).

    Identical token rows share one pass: each row is packed into one int64 key
    (base 41, [MASK] = 0, action a = a + 1, first position most significant), so
    ``np.unique`` of the keys yields the distinct rows in the same (lexicographic)
    order as ``np.unique(rows, axis=0)`` did, and the batch fed to the model is
    exactly the one the reference code fed it.

    Modes (DESIGN: fp32 eager is the reference; the others change float results):

    * ``precision="fp32", compile=False``: ``model.encode`` on the unique rows, heads
      at the sampled position only: bit-identical to the plain implementation.
    * ``precision="bf16"``: a bfloat16 copy of the model (``inference_model``); the
      last layer runs its queries and MLP at the sampled position only (``encode_at``).
    * ``compile=True`` (with either precision): ``torch.compile`` (inductor,
      ``dynamic=False``) of that forward with ``short_attention``, the position passed
      as a tensor so one graph serves every step, unique rows padded to a ``BUCKETS``
      size so that four graphs serve every pass. Padding rows are [MASK] rows; rows
      never interact, so they do not change the real rows. Graphs are compiled by
      ``warmup`` (the planner's ``prepare``, before its first decision), never inside
      a decision. A missing toolchain or any compiler error: one warning on stderr,
      then eager.

    In both fast modes, passes of at most ``REFERENCE_ROWS`` unique rows run the fp32
    reference, and the condition token is always computed in fp32.
    """

    def __init__(self, model: PlanDenoiser, precision: str = "fp32", compile: bool = False,
                 buckets: tuple[int, ...] = BUCKETS):
        self.model = model
        self.precision = precision
        self.net, self._compiled = shared_inference(model, precision, compile)
        self.dtype = next(self.net.parameters()).dtype
        self.buckets = tuple(buckets)
        self.forward_calls = 0
        self.forward_rows = 0
        self._warmed: tuple[int, int, bool, int] | None = None

    @property
    def compiled(self) -> bool:
        """Whether passes run through the compiled graphs (False after a fallback)."""
        return self._compiled is not None and not self._compiled.failed

    @property
    def compile_s(self) -> float:
        """Seconds spent compiling graphs of this runner's net in this process."""
        return 0.0 if self._compiled is None else self._compiled.compile_s

    # ------------------------------------------------------------------ condition
    @torch.inference_mode()
    def condition(self, rows: np.ndarray, piece: int, next_piece: int) -> torch.Tensor:
        """Condition token ``(1, d)`` of one board ``rows (1, 20)`` and its two pieces.

        Always fp32 (the reference model: one board, nothing to gain); the passes cast it
        to their own precision."""
        board = torch.from_numpy(T.unpack_rows(rows).astype(np.float32))
        return self.model.condition(board, torch.tensor([piece]), torch.tensor([next_piece]))

    # ------------------------------------------------------------------ the bare pass
    @torch.inference_mode()
    def forward(self, cond: torch.Tensor, rot: torch.Tensor, xs: torch.Tensor,
                position: int | None) -> tuple[torch.Tensor, torch.Tensor]:
        """Float32 logits of token rows ``rot, xs (B,H)``: at ``position`` ``(B,4)``,
        ``(B,10)``, else ``(B,H,4)``, ``(B,H,10)``. The model's cost, nothing else."""
        fast = rot.shape[0] > REFERENCE_ROWS
        if self.compiled and fast:
            out = self._compiled(cond.to(self.dtype), rot, xs, position, self.buckets)
            if out is not None:
                return out
        if self.precision == "fp32" or not fast:  # the reference: the plain implementation
            return self.model.heads(self.model.encode(cond, rot, xs, position))
        cond = cond.to(self.dtype)
        if position is None:
            return self.net.heads(self.net.encode(cond, rot, xs))
        return self.net.heads(self.net.encode_at(cond, rot, xs, torch.tensor([position])))

    @torch.inference_mode()
    def warmup(self, K: int, H: int, at_position: bool) -> None:
        """Compile now every graph that passes of at most K rows need (no-op when eager),
        so that compilation never lands inside a timed decision."""
        if not self.compiled:
            return
        self._warmed = (K, H, at_position, torch.get_num_threads())
        cond = torch.zeros((1, self.model.cfg.d_model))
        sizes = sorted({bucket_size(n, self.buckets) for n in range(REFERENCE_ROWS + 1, K + 1)})
        before = self._compiled.compile_s
        for size in sizes:
            rot = torch.full((size, H), ROT_MASK, dtype=torch.long)
            xs = torch.full((size, H), X_MASK, dtype=torch.long)
            self.forward(cond, rot, xs, 0 if at_position else None)
            if not self.compiled:
                return
        spent = self._compiled.compile_s - before
        if spent > 0:
            print(f"note: compiled the denoiser ({self.precision}, H={H}, "
                  f"{'one position' if at_position else 'all positions'}, batch sizes "
                  f"{', '.join(map(str, sizes))}) in {spent:.1f} s", file=sys.stderr, flush=True)

    def ready(self, K: int, H: int, at_position: bool) -> None:
        """``warmup`` unless already done for these shapes and the current torch thread
        count (the graphs are specialised to it, and eval sets ``--threads`` after
        building the planner). A no-op when eager."""
        if self.compiled and self._warmed != (K, H, at_position, torch.get_num_threads()):
            self.warmup(K, H, at_position)

    # ------------------------------------------------------------------ unique rows
    @torch.inference_mode()
    def unique_logits(self, cond: torch.Tensor, actions: np.ndarray, known: np.ndarray,
                      position: int | None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Logits of the distinct token rows of ``actions (B,H)`` (``known`` True: a placed
        action, else [MASK]) and ``inverse (B,)``: row b's logits are ``l[inverse[b]]``.

        ``position`` given: ``(U,4)`` and ``(U,10)`` at that position; else ``(U,H,4)``
        and ``(U,H,10)``.
        """
        B, H = actions.shape
        digits = np.where(known, actions + 1, 0)
        if H <= MAX_KEY_H:
            powers = KEY_BASE ** np.arange(H - 1, -1, -1, dtype=np.int64)
            _, first, inverse = np.unique(digits @ powers, return_index=True,
                                          return_inverse=True)
            uniq = digits[first]
        else:
            uniq, inverse = np.unique(digits, axis=0, return_inverse=True)
        inverse = inverse.reshape(-1)
        rot = torch.from_numpy(np.where(uniq > 0, (uniq - 1) // 10, ROT_MASK))
        xs = torch.from_numpy(np.where(uniq > 0, (uniq - 1) % 10, X_MASK))
        l_rot, l_x = self.forward(cond, rot, xs, position)
        self.forward_calls += 1
        self.forward_rows += len(uniq)
        return l_rot.numpy(), l_x.numpy(), inverse

    def logits(self, cond: torch.Tensor, actions: np.ndarray, known: np.ndarray,
               position: int | None) -> tuple[np.ndarray, np.ndarray]:
        """Rotation and x logits for token rows ``actions (B,H)`` where ``known`` is True.

        ``position`` given: logits at that position only, ``(B,4)`` and ``(B,10)``;
        else at every position, ``(B,H,4)`` and ``(B,H,10)``. Identical rows share a pass.
        """
        l_rot, l_x, inverse = self.unique_logits(cond, actions, known, position)
        return l_rot[inverse], l_x[inverse]


class CompiledDenoiser:
    """``torch.compile`` (inductor, ``dynamic=False``) of both forwards of one inference
    net, the shapes compiled so far, and whether compiling failed.

    A missing C++ toolchain, a compiler error or dynamo's recompile limit surfaces at
    the first call of a shape: that call warns once on stderr and returns None, and
    every user of this object runs eager from then on (never a silent fallback).
    """

    freezing = False
    """``torch._inductor.config.freezing`` while compiling (weights become constants of
    the graph, prepacked for the CPU's GEMM library). Off: on this 2-core EPYC (no AMX)
    it made no measurable difference to the forward (bf16 7.75 vs 7.86 ms, fp32 10.9 vs
    10.8 ms at K=64 H=8), while frozen graphs miss inductor's FX graph cache, so every
    process compiled from scratch (5 graphs: 49 s warm-cache vs 12 s unfrozen)."""

    def __init__(self, net: PlanDenoiser):
        import torch._dynamo
        import torch._inductor.config

        self.inductor_config = torch._inductor.config
        # one graph per (forward, batch size, H); several planners in a process add theirs
        cfg = self.dynamo_config = torch._dynamo.config
        cfg.recompile_limit = max(cfg.recompile_limit, 64)
        cfg.accumulated_recompile_limit = max(cfg.accumulated_recompile_limit, 1024)
        self.fns = {True: torch.compile(_AtPosition(net), dynamic=False),
                    False: torch.compile(_AllPositions(net), dynamic=False)}
        self.warm: set[tuple[bool, int, int, int]] = set()
        self.failed = False
        self.compile_s = 0.0

    def __call__(self, cond: torch.Tensor, rot: torch.Tensor, xs: torch.Tensor,
                 position: int | None, buckets: tuple[int, ...]
                 ) -> tuple[torch.Tensor, torch.Tensor] | None:
        n, H = rot.shape
        # dynamo guards on a tensor's dispatch keys: an inference tensor and a normal one
        # would each get their own graph (a silent recompile), so hand over only the former
        cond, rot, xs = (t if t.is_inference() else t.clone() for t in (cond, rot, xs))
        size = bucket_size(n, buckets)
        if size > n:  # pad with [MASK] rows: rows never interact
            rot = torch.cat([rot, rot.new_full((size - n, H), ROT_MASK)])
            xs = torch.cat([xs, xs.new_full((size - n, H), X_MASK)])
        at = position is not None
        args = (cond, rot, xs, torch.tensor([position])) if at else (cond, rot, xs)
        # the thread count is part of dynamo's guards: another count is another graph
        key = (at, size, H, torch.get_num_threads())
        if key in self.warm:
            l_rot, l_x = self.fns[at](*args)
            return l_rot[:n], l_x[:n]
        t0 = time.perf_counter()
        try:
            # (compile(options={"freezing": True}) does not reach the freezing pass in
            # torch 2.13: the config is patched around the compiling call instead)
            with self.dynamo_config.patch(fail_on_recompile_limit_hit=True), \
                    self.inductor_config.patch(freezing=self.freezing):
                l_rot, l_x = self.fns[at](*args)
        except Exception as exc:  # no toolchain, recompile limit, compiler bug
            _warn(f"--compile failed ({_one_line(exc)}); running the denoiser eager")
            self.failed = True
            return None
        self.compile_s += time.perf_counter() - t0
        self.warm.add(key)
        return l_rot[:n], l_x[:n]


def _one_line(exc: BaseException) -> str:
    text = str(exc).strip().splitlines()
    return f"{type(exc).__name__}: {text[0][:160]}" if text else type(exc).__name__


_SHARED: dict[tuple[int, str, bool],
              tuple[weakref.ref, tuple, PlanDenoiser, CompiledDenoiser | None]] = {}
"""Inference nets and compiled graphs per (model, precision, compile) in this process:
planners of one model (a bench grid, every episode of an eval) share them instead of
copying and compiling again. An entry is reused only while the model object is alive
and none of its parameters was modified in place since (their version counters)."""


def _signature(model: PlanDenoiser) -> tuple:
    return tuple((id(p), p._version) for p in model.parameters())


def shared_inference(model: PlanDenoiser, precision: str,
                     compile: bool) -> tuple[PlanDenoiser, CompiledDenoiser | None]:
    """``(net, compiled forwards or None)`` for ``model`` in this mode, built once."""
    key = (id(model), precision, bool(compile))
    hit = _SHARED.get(key)
    sig = _signature(model)
    if hit is not None and hit[0]() is model and hit[1] == sig:
        return hit[2], hit[3]
    net = inference_model(model, precision)
    compiled = None
    if compile:
        try:
            compiled = CompiledDenoiser(net)
        except Exception as exc:  # a torch build without the compiler stack
            _warn(f"--compile unavailable ({_one_line(exc)}); running the denoiser eager")
    _SHARED[key] = (weakref.ref(model), sig, net, compiled)
    return net, compiled


def _imagined_pieces(state: PlanState, rng: np.random.Generator, horizon: int,
                     oracle: bool) -> np.ndarray:
    future = state.true_future(horizon) if oracle else rng.integers(T.N_PIECES, size=horizon)
    return np.concatenate([[state.piece, state.next_piece], future]).astype(np.int64)


def sample_masked(runner: DenoiserRunner, state: PlanState, K: int, H: int, tau: float,
                  rng: np.random.Generator, pieces: np.ndarray) -> Candidates:
    """Feasibility-masked autoregressive sampling of K plans, batched over K."""
    cond = runner.condition(state.rows, state.piece, state.next_piece)
    rows = np.repeat(state.rows, K, axis=0)
    actions = np.zeros((K, H), dtype=np.int64)
    lines = np.zeros(K, dtype=np.int64)
    dead = np.zeros(K, dtype=bool)
    feas = np.repeat(T.valid_mask_rows(state.rows, pieces[:1]), K, axis=0)  # (K, 40)
    dead |= ~feas.any(axis=1)
    masked_sum, masked_n = 0, 0
    known = np.zeros((K, H), dtype=bool)
    for h in range(H):
        live = np.flatnonzero(~dead)
        if live.size == 0:
            break
        f = feas[live]
        l_rot, l_x, inverse = runner.unique_logits(cond, actions[live], known[live], position=h)
        joint = (l_rot[:, :, None] + l_x[:, None, :]).reshape(-1, T.N_ACTIONS) / tau
        joint = np.where(f, joint[inverse], NEG)
        masked_sum += int((~f).sum())
        masked_n += f.size
        a = sample_categorical(joint, rng.random(live.size))
        new_rows, n_lines, over = T.place_rows(rows[live], np.full(live.size, pieces[h]), a)
        rows[live] = new_rows
        lines[live] += n_lines
        actions[live, h] = a
        known[live, h] = True
        nxt = T.valid_mask_rows(new_rows, np.full(live.size, pieces[h + 1]))
        feas[live] = nxt
        dead[live] = over | ~nxt.any(axis=1)
    return Candidates(actions, rows, lines, dead, np.ones(K, dtype=bool), pieces,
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
                   tau: float, rng: np.random.Generator) -> np.ndarray:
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


def simulate(state: PlanState, actions: np.ndarray, pieces: np.ndarray) -> Candidates:
    """Play K given plans on copies of the board; an infeasible action makes a plan unusable."""
    K, H = actions.shape
    rows = np.repeat(state.rows, K, axis=0)
    lines = np.zeros(K, dtype=np.int64)
    dead = np.zeros(K, dtype=bool)
    usable = np.ones(K, dtype=bool)
    feas = np.repeat(T.valid_mask_rows(state.rows, pieces[:1]), K, axis=0)
    dead |= ~feas.any(axis=1)
    for h in range(H):
        live = np.flatnonzero(~dead & usable)
        if live.size == 0:
            break
        a = actions[live, h]
        ok = feas[live, a]
        usable[live[~ok]] = False
        live, a = live[ok], a[ok]
        new_rows, n_lines, over = T.place_rows(rows[live], np.full(live.size, pieces[h]), a)
        rows[live] = new_rows
        lines[live] += n_lines
        nxt = T.valid_mask_rows(new_rows, np.full(live.size, pieces[h + 1]))
        feas[live] = nxt
        dead[live] = over | ~nxt.any(axis=1)
    return Candidates(actions, rows, lines, dead, usable, pieces, 0.0)


def rollout_scores(c: Candidates, death_penalty: float) -> np.ndarray:
    """Section-2 score of each candidate, ``-inf`` for unusable ones, ``(K,)`` float64."""
    v = T.heuristic_score_rows(c.rows, c.lines, c.dead, death_penalty)
    return np.where(c.usable, v, -np.inf)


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
                 oracle_pieces: bool = False, critic=None, seed_salt: int = 1,
                 precision: str = "fp32", compile: bool = False):
        if H > model.cfg.horizon:
            raise UserError(f"--H {H} exceeds the denoiser's trained horizon "
                            f"{model.cfg.horizon}; use --H {model.cfg.horizon} or less")
        if rerank != "heuristic" and critic is None:
            raise UserError(f"--rerank {rerank} needs a critic checkpoint (--dqn PATH)")
        self.model = model.eval()
        self.runner = DenoiserRunner(self.model, precision=precision, compile=compile)
        self.K, self.H, self.S, self.tau = K, H, S, tau
        self.constraint, self.rerank_mode, self.alpha = constraint, rerank, alpha
        self.death_penalty, self.oracle = death_penalty, oracle_pieces
        self.critic = critic
        self.seed_salt = seed_salt
        self.rng = np.random.default_rng(0)

    @classmethod
    def from_config(cls, cfg) -> DiffusionPlanner:
        from ..planning.denoiser import load_denoiser

        model, _ = load_denoiser(cfg.denoiser)
        critic = None
        if cfg.rerank != "heuristic":
            from ..planning.critic import DQNCritic, load_dqn

            critic = DQNCritic(load_dqn(cfg.dqn))
        return cls(model, oracle_pieces=cfg.oracle_pieces, critic=critic,
                   **cfg.planner_options())

    def start_episode(self, seed: int, episode: int) -> None:
        self.rng = np.random.default_rng([int(seed), int(episode), self.seed_salt])

    def sample(self, state: PlanState) -> Candidates:
        pieces = _imagined_pieces(state, self.rng, self.H, self.oracle)
        if self.constraint == "mask":
            return sample_masked(self.runner, state, self.K, self.H, self.tau, self.rng, pieces)
        actions = sample_maskgit(self.runner, state, self.K, self.H, self.S, self.tau, self.rng)
        return simulate(state, actions, pieces)

    def prepare(self) -> None:
        """Compile the denoiser's graphs now (``compile=True``; else a no-op). ``plan``
        does it before its first decision (outside the decision's latency) and again
        if the torch thread count changes."""
        self.runner.ready(self.K, self.H, at_position=self.constraint == "mask")

    def plan(self, state: PlanState) -> Decision:
        self.prepare()
        t0 = time.perf_counter()
        cands = self.sample(state)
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
        )
