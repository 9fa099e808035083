"""What makes the planner's forward passes fast, kept apart from what they compute.

The policy (samplers, simulation, reranking, ``DiffusionPlanner.plan``) is
``maskgit.planner``; this module is the machinery under it:

* ``DenoiserRunner``: the condition token once per decision, identical token rows
  de-duplicated through one packed int64 key per row, heads at the sampled position;
* ``inference_model``: the bf16 copy of a model (``--precision bf16``);
* ``CompiledDenoiser``: ``torch.compile`` graphs in fixed batch buckets (``--compile``);
* ``shared_inference``: one inference net and one set of graphs per model and mode in a
  process, shared by every planner of that model.

fp32 eager is the reference: it gives the same float bits as the plain forward, hence
the same decisions; the fast modes change float results (documented per mode).
"""

from __future__ import annotations

import copy
import math
import sys
import time
import weakref

import numpy as np
import torch
from torch import nn

from ...errors import one_line, warn
from ...game import engine as T
from ..base import PlanningError
from ..device import module_device
from ..timing import NO_TIMER, NullTimer, StageTimer
from .model import ROT_MASK, X_MASK, PlanDenoiser
from .spec import PRECISIONS

# ---------------------------------------------------------------------------- inference copies
FP32_IN_BF16 = ("ln_f.", "rot_head.", "x_head.")
"""Parameters a bf16 inference copy keeps in fp32 (the logits keep fp32 resolution)."""


def inference_model(model: PlanDenoiser, precision: str = "fp32") -> PlanDenoiser:
    """The model to run the planner's passes with, in eval mode.

    ``fp32``: ``model`` itself. ``bf16``: a copy whose parameters are bfloat16 (the
    matrix products run on the CPU's bf16 units where it has them), except the final
    LayerNorm and the two heads, which stay fp32 so the logits keep fp32 resolution.
    The original model is never modified.
    """
    if precision not in PRECISIONS:
        raise PlanningError(f"precision must be one of {', '.join(PRECISIONS)} (got {precision!r})")
    if precision == "fp32":
        return model.eval()
    net = copy.deepcopy(model).eval()
    for name, p in net.named_parameters():
        if not name.startswith(FP32_IN_BF16):
            p.data = p.data.to(torch.bfloat16)
    return net



KEY_BASE = T.N_ACTIONS + 1
"""Digits of a packed token row: 0 for [MASK], ``a + 1`` for a known action ``a``."""
MAX_KEY_H = int(math.floor(63 * math.log(2) / math.log(KEY_BASE)))
"""Longest row a packed int64 key holds (11); longer rows fall back to ``np.unique(axis=0)``."""
BUCKETS = (16, 32, 48, 64)
"""Batch sizes of the compiled graphs: a pass of n unique rows is padded up to the next
one (beyond the last, to a multiple of it), so four graphs serve every pass of K <= 64.
With the trained model the passes at K=64 hold 1, ~12, ~41 and then 59-64 unique rows;
against (16, 64) these buckets pad 13% fewer rows at H=4 and 5% fewer at H=8, so a
compiled decision is faster (the same actions) for a few seconds more compiling per graph
pair (measured in docs/reproduction.md, "What moved the figures")."""
REFERENCE_ROWS = 8
"""Passes of at most this many unique rows run the fp32 eager reference in every mode
(step 0 of every decision has one row, step 1 about a dozen): there per-operation costs
dominate, so bf16 eager is slower than fp32 below about 12 rows on a CPU and a compiled
graph saves nothing. It also makes the first action's distribution exactly fp32's."""


def bucket_size(n: int, buckets: tuple[int, ...] = BUCKETS) -> int:
    """The compiled batch size that holds ``n`` rows."""
    for b in buckets:
        if n <= b:
            return b
    return -(-n // buckets[-1]) * buckets[-1]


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

    The passes run on the device of the model's parameters (``--device``): inputs are
    moved there, logits come back as CPU numpy arrays (on the CPU both moves are no-ops).
    """

    def __init__(self, model: PlanDenoiser, precision: str = "fp32", compile: bool = False,
                 buckets: tuple[int, ...] = BUCKETS):
        self.model = model
        self.precision = precision
        self.net, self._compiled = shared_inference(model, precision, compile)
        self.dtype = next(self.net.parameters()).dtype
        self.device = module_device(model)
        self.buckets = tuple(buckets)
        self.forward_calls = 0
        self.forward_rows = 0
        self.timer: NullTimer | StageTimer = NO_TIMER
        """Stage timers (set by the planner for ``bench``): every pass is ``forward``."""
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
        with self.timer.stage("forward"):
            board = torch.from_numpy(T.unpack_rows(rows).astype(np.float32)).to(self.device)
            return self.model.condition(board, torch.tensor([piece], device=self.device),
                                        torch.tensor([next_piece], device=self.device))

    # ------------------------------------------------------------------ the bare pass
    @torch.inference_mode()
    def forward(self, cond: torch.Tensor, rot: torch.Tensor, xs: torch.Tensor,
                position: int | None) -> tuple[torch.Tensor, torch.Tensor]:
        """Float32 logits of token rows ``rot, xs (B,H)``: at ``position`` ``(B,4)``,
        ``(B,10)``, else ``(B,H,4)``, ``(B,H,10)``, on the model's device. The model's
        cost, nothing else (the token rows are moved to the model's device first)."""
        with self.timer.stage("forward"):
            return self._forward(cond, rot.to(self.device), xs.to(self.device), position)

    def _forward(self, cond: torch.Tensor, rot: torch.Tensor, xs: torch.Tensor,
                 position: int | None) -> tuple[torch.Tensor, torch.Tensor]:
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
        return self.net.heads(self.net.encode_at(cond, rot, xs,
                                                 torch.tensor([position], device=rot.device)))

    @torch.inference_mode()
    def warmup(self, K: int, H: int, at_position: bool) -> None:
        """Compile now every graph that passes of at most K rows need (no-op when eager),
        so that compilation never lands inside a timed decision."""
        if not self.compiled:
            return
        self._warmed = (K, H, at_position, torch.get_num_threads())
        cond = torch.zeros((1, self.model.cfg.d_model), device=self.device)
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
        with self.timer.detail("runner_logits"):
            return self._unique_logits(cond, actions, known, position)

    def _unique_logits(self, cond: torch.Tensor, actions: np.ndarray, known: np.ndarray,
                       position: int | None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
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
        return l_rot.cpu().numpy(), l_x.cpu().numpy(), inverse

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
    the graph, prepacked for the CPU's GEMM library). Off: on a CPU without AMX it makes
    no measurable difference to the forward (docs/reproduction.md), while frozen graphs
    miss inductor's FX graph cache, so every process would compile from scratch (several
    times the start-up of unfrozen graphs, which the cache serves)."""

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
        args = ((cond, rot, xs, torch.tensor([position], device=rot.device)) if at
                else (cond, rot, xs))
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
            warn(f"--compile failed ({one_line(exc)}); running the denoiser eager")
            self.failed = True
            return None
        self.compile_s += time.perf_counter() - t0
        self.warm.add(key)
        return l_rot[:n], l_x[:n]


_SHARED: dict[tuple[int, str, bool],
              tuple[weakref.ref, tuple, PlanDenoiser, CompiledDenoiser | None]] = {}
"""Inference nets and compiled graphs per (model, precision, compile) in this process:
planners of one model (a bench grid, every episode of an eval) share them instead of
copying and compiling again. An entry is reused only while the model object is alive
and none of its parameters was modified in place or moved to another device since
(their version counters and devices)."""


def _signature(model: PlanDenoiser) -> tuple:
    return tuple((id(p), p._version, p.device) for p in model.parameters())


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
            warn(f"--compile unavailable ({one_line(exc)}); running the denoiser eager")
    _SHARED[key] = (weakref.ref(model), sig, net, compiled)
    return net, compiled


