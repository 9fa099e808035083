"""The v2 plan model: a piece-aware causal Transformer over H placements, with a KV cache.

v1 (``maskgit.model.PlanDenoiser``) denoises H action tokens in parallel and never sees the imagined
pieces its plan places. v2 is autoregressive and conditions every placement on the
piece it places:

* token 0, the condition: board ``(B,20,10)`` -> Conv(1->c, 3x3) -> ReLU -> Conv(c->c,
  3x3) -> ReLU -> MaxPool 2 -> flatten ``(c*50)``, concatenated with 16-d embeddings of
  the current piece c and the next piece n (one table), Linear to d; plus ``pos_emb[0]``;
* token h = 1..H, the placement h: ``piece_emb[p_h] + prev_emb[a_{h-1}] + pos_emb[h]``,
  ``p_h`` the piece placed at h (c, n, then imagined pieces), ``a_0`` = BOS (index 40);
* pre-LN causal blocks (token h attends to 0..h), final LayerNorm, one joint head
  ``Linear(d, 40)``: the output of token h is the logits of the action id ``a_h``.

Training is teacher forcing (``forward``, ``v2_loss``) with the cross-entropy restricted
to the actions feasible at each window position (``window_feasibility``);
``first_action_metrics`` scores held-out windows. Inference appends one token per row
and call (``start`` or ``start_first``, then ``step``) into a preallocated ``KVCache``,
so a horizon step costs one token's projections and MLP per row and attention over at
most H+1 cached keys, not a forward over the whole sequence. Checkpoints
(``save_plan_model_v2`` / ``load_plan_model_v2``) use the shared ``checkpoints`` format
with their config in the metadata.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from ...errors import one_line, warn
from ...game import engine as T
from ..checkpoints import check_format, load_weights, parse_config, read_metadata, save_checkpoint
from .spec import ARCH_NAME, CHECKPOINT_FORMAT

BOS = T.N_ACTIONS
"""``prev_emb`` index of the token before the first placement (there is no a_0)."""
NEG = -1.0e9
"""Logit of an infeasible action in the loss (finite, so a row never becomes NaN)."""
ARCHITECTURE = "PlanModelV2"


@dataclass
class PlanModelV2Config:
    """Every hyperparameter of ``PlanModelV2``; ``PlanModelV2(PlanModelV2Config(**asdict(cfg)))``
    rebuilds the architecture (nanoGPT's ``model_args``)."""

    horizon: int = 8
    d_model: int = 128
    n_layers: int = 2
    n_heads: int = 4
    d_ff: int = 256
    dropout: float = 0.1
    conv_channels: int = 32
    piece_dim: int = 16  # the condition's piece table (c and n), as in v1

    def __post_init__(self) -> None:
        if self.horizon < 1:
            raise ValueError(f"horizon must be at least 1 (got {self.horizon})")
        if self.d_model % self.n_heads:
            raise ValueError(f"d_model {self.d_model} is not a multiple of n_heads "
                             f"{self.n_heads}")


# ---------------------------------------------------------------------------- the KV cache
class KVCache:
    """Keys and values of the tokens appended so far, for B rows of one decision.

    Two parts, each ``(positions, n_layers, batch, 2d)`` float32, keys in ``[..., :d]``
    and values in ``[..., d:]`` (heads side by side):

    * ``shared (S, L, 1, 2d)``: positions ``0..S-1``, the same for every row (or None,
      S = 0). ``expand`` of a one-row cache moves its positions here instead of copying
      them B times: in a decision, the condition token and the first placement's token
      are common to all candidates, so the tail's rows never store or gather them, and
      attention reads them once for all rows.
    * ``rows (T_max - S, L, B, 2d)``: positions ``S..``, one per row, preallocated up to
      the cache's capacity (at most ``horizon + 1``); positions ``>= length`` unwritten.
      Time is the outer axis so the filled part ``rows[:length - S]`` is one contiguous
      block, the only part ``select`` copies.

    All rows have the same length (one token per row per ``step``). ``weights`` are the
    model's parameter tensors (references, not copies) gathered once by ``start``, so that
    a ``step`` does no module attribute look-ups.
    """

    __slots__ = ("shared", "rows", "length", "weights")

    def __init__(self, shared: torch.Tensor | None, rows: torch.Tensor, length: int,
                 weights: tuple):
        self.shared = shared
        self.rows = rows
        self.length = length
        self.weights = weights

    @property
    def n_shared(self) -> int:
        return 0 if self.shared is None else self.shared.shape[0]

    @property
    def batch(self) -> int:
        return self.rows.shape[2]

    @property
    def capacity(self) -> int:
        return self.n_shared + self.rows.shape[0]

    @torch.inference_mode()
    def select(self, index: torch.Tensor | np.ndarray) -> KVCache:
        """A new cache of the rows ``index (B',)`` (long; repeats allowed), in that order.
        Copies the filled per-row positions only; the shared part is shared."""
        index = torch.as_tensor(index, dtype=torch.long, device=self.rows.device)
        n = self.length - self.n_shared
        shape = self.rows.shape
        rows = self.rows.new_empty((shape[0], shape[1], index.numel(), shape[3]))
        if n:
            torch.index_select(self.rows[:n], 2, index, out=rows[:n])
        return KVCache(self.shared, rows, self.length, self.weights)

    @torch.inference_mode()
    def expand(self, n: int) -> KVCache:
        """A new cache with every row repeated ``n`` times, consecutively (row b becomes rows
        ``b*n .. b*n+n-1``). From a one-row cache, the n copies share its positions
        (no copy: they become the shared part) and get fresh per-row storage."""
        if self.batch != 1:
            return self.select(torch.arange(self.batch).repeat_interleave(n))
        filled = self.rows[: self.length - self.n_shared]
        shared = filled if self.shared is None else torch.cat([self.shared, filled])
        shape = self.rows.shape
        rows = self.rows.new_empty((self.capacity - self.length, shape[1], n, shape[3]))
        return KVCache(shared, rows, self.length, self.weights)


# ---------------------------------------------------------------------------- the model
class CausalBlock(nn.Module):
    """Pre-LN Transformer layer with causal self-attention and a GELU MLP."""

    def __init__(self, cfg: PlanModelV2Config):
        super().__init__()
        d = cfg.d_model
        self.n_heads = cfg.n_heads
        self.hd = d // cfg.n_heads
        self.ln1 = nn.LayerNorm(d)
        self.qkv = nn.Linear(d, 3 * d)  # fused: one matrix product per token
        self.proj = nn.Linear(d, d)
        self.ln2 = nn.LayerNorm(d)
        self.fc1 = nn.Linear(d, cfg.d_ff)
        self.fc2 = nn.Linear(cfg.d_ff, d)
        self.drop = nn.Dropout(cfg.dropout)
        self.p_drop = cfg.dropout

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """``x (B, T, d)`` -> ``(B, T, d)``; token t sees tokens 0..t."""
        b, t, d = x.shape
        q, k, v = self.qkv(self.ln1(x)).view(b, t, 3, self.n_heads, self.hd) \
            .permute(2, 0, 3, 1, 4)
        att = F.scaled_dot_product_attention(
            q, k, v, dropout_p=self.p_drop if self.training else 0.0, is_causal=True)
        x = x + self.drop(self.proj(att.transpose(1, 2).reshape(b, t, d)))
        return x + self.drop(self.fc2(self.drop(F.gelu(self.fc1(self.ln2(x))))))

    def prefill(self, x: torch.Tensor, rows: torch.Tensor, w: tuple) -> torch.Tensor:
        """``forward`` without dropout that also stores each token's key and value:
        ``x (B, T, d)``, ``rows (T_r >= T, B, 2d)`` this layer's per-row cache slice, ``w``
        its ``step_weights()`` (functional calls, as in ``step``)."""
        l1w, l1b, l1e, qkv_w, qkv_b, proj_w, proj_b, l2w, l2b, l2e, fc1_w, fc1_b, fc2_w, fc2_b = w
        b, t, d = x.shape
        x = x.reshape(b * t, d)
        qkv = torch.addmm(qkv_b, torch.layer_norm(x, (d,), l1w, l1b, l1e), qkv_w).view(b, t, -1)
        rows[:t].copy_(qkv[..., d:].transpose(0, 1))
        q, k, v = qkv.view(b, t, 3, self.n_heads, self.hd).permute(2, 0, 3, 1, 4)
        att = F.scaled_dot_product_attention(q, k, v, is_causal=True)
        x = torch.addmm(proj_b, att.transpose(1, 2).reshape(b * t, d), proj_w).add_(x)
        h = F.gelu(torch.addmm(fc1_b, torch.layer_norm(x, (d,), l2w, l2b, l2e), fc1_w))
        return torch.addmm(fc2_b, h, fc2_w).add_(x).view(b, t, d)

    def step_weights(self) -> tuple:
        """This layer's parameters in the order ``step`` takes them (matrices transposed
        as views, so in-place updates of the parameters stay visible)."""
        return (self.ln1.weight, self.ln1.bias, self.ln1.eps, self.qkv.weight.t(),
                self.qkv.bias, self.proj.weight.t(), self.proj.bias, self.ln2.weight,
                self.ln2.bias, self.ln2.eps, self.fc1.weight.t(), self.fc1.bias,
                self.fc2.weight.t(), self.fc2.bias)


def block_step(x: torch.Tensor, shared: torch.Tensor | None, rows: torch.Tensor, t: int,
               nh: int, hd: int, w: tuple) -> torch.Tensor:
    """One new token per row at position ``t`` through one layer of ``nh`` heads of ``hd``:
    ``x (B, d)`` -> ``(B, d)``, no dropout.

    ``shared (S, 1, 2d)`` or None and ``rows (T_r, B, 2d)`` are this layer's slices of
    the cache (``KVCache``), ``w`` its ``CausalBlock.step_weights()``. The token's key and
    value are written at ``rows[t - S]`` and its query attends to positions ``0..t``.
    Functional calls only (no module dispatch), and the attention as broadcast
    products: with at most 9 keys per row, a (B*heads)-batch of tiny matrix products
    (SDPA, bmm) cost 2-3x more on this CPU than one elementwise product and a sum.
    A free function of tensors and ints, so that ``--compile`` can trace it once for
    every layer (``CompiledStep``).
    """
    l1w, l1b, l1e, qkv_w, qkv_b, proj_w, proj_b, l2w, l2b, l2e, fc1_w, fc1_b, fc2_w, fc2_b = w
    b, d = x.shape
    n_sh = 0 if shared is None else shared.shape[0]
    qkv = torch.addmm(qkv_b, torch.layer_norm(x, (d,), l1w, l1b, l1e), qkv_w)  # (B, 3d)
    r = t - n_sh + 1  # per-row positions after this token
    rows[r - 1].copy_(qkv[:, d:])
    q = qkv[:, :d].view(b, nh, hd)
    kv = rows[:r]
    scores = (kv[..., :d].view(r, b, nh, hd) * q).sum(-1)  # (r, B, heads)
    if n_sh:  # the shared positions: one key for all rows, broadcast
        scores = torch.cat([(shared[..., :d].view(n_sh, 1, nh, hd) * q).sum(-1), scores])
    p = torch.softmax(scores.mul_(1.0 / math.sqrt(hd)), dim=0).unsqueeze(-1)
    att = (p[n_sh:] * kv[..., d:].view(r, b, nh, hd)).sum(0)  # (B, heads, hd)
    if n_sh:
        att += (p[:n_sh] * shared[..., d:].view(n_sh, 1, nh, hd)).sum(0)
    x = torch.addmm(proj_b, att.view(b, d), proj_w).add_(x)
    h = F.gelu(torch.addmm(fc1_b, torch.layer_norm(x, (d,), l2w, l2b, l2e), fc1_w))
    return torch.addmm(fc2_b, h, fc2_w).add_(x)


class CompiledStep:
    """``--compile`` on the causal model: ``block_step`` through ``torch.compile``
    (inductor, dynamic shapes, so one graph family serves every layer, batch size and cache
    length); the prefill, the embeddings and the head stay eager. Fusing the float work
    changes its rounding, so compiled decisions differ from eager fp32's (their own
    digests, which may also differ between CPUs); eager fp32 stays the reference. A
    compiler error (no C++ toolchain, a compiler bug) at any call: one warning on stderr,
    and this step and every later one run eager."""

    def __init__(self) -> None:
        self.fn = torch.compile(block_step, dynamic=True)
        self.failed = False
        self.warm = False  # the planner's ``prepare`` traced it

    def __call__(self, *args: Any) -> torch.Tensor:
        if not self.failed:
            try:
                return self.fn(*args)
            except Exception as exc:  # no toolchain, recompile limit, compiler bug
                warn(f"--compile failed ({one_line(exc)}); running the causal decode eager")
                self.failed = True
        return block_step(*args)


class PlanModelV2(nn.Module):
    """Piece-aware causal plan model (module docstring); logits over the 40 action ids."""

    def __init__(self, cfg: PlanModelV2Config):
        super().__init__()
        self.cfg = cfg
        c, d = cfg.conv_channels, cfg.d_model
        self.conv1 = nn.Conv2d(1, c, 3, padding=1)
        self.conv2 = nn.Conv2d(c, c, 3, padding=1)
        self.cond_piece_emb = nn.Embedding(T.N_PIECES, cfg.piece_dim)
        self.cond = nn.Linear(c * (T.ROWS // 2) * (T.COLS // 2) + 2 * cfg.piece_dim, d)
        self.piece_emb = nn.Embedding(T.N_PIECES, d)
        self.prev_emb = nn.Embedding(T.N_ACTIONS + 1, d)  # + BOS
        self.pos_emb = nn.Parameter(torch.zeros(cfg.horizon + 1, d))
        self.drop = nn.Dropout(cfg.dropout)
        self.blocks = nn.ModuleList(CausalBlock(cfg) for _ in range(cfg.n_layers))
        self.ln_f = nn.LayerNorm(d)
        self.head = nn.Linear(d, T.N_ACTIONS)
        self.apply(self._init_weights)
        self.block_step = block_step
        """How a layer steps one token (``block_step``; ``CompiledStep`` under ``--compile``)."""
        nn.init.normal_(self.pos_emb, std=0.02)

    @staticmethod
    def _init_weights(m: nn.Module) -> None:
        # nanoGPT's: small normal weights, zero biases (convolutions keep torch's default)
        if isinstance(m, (nn.Linear, nn.Embedding)):
            nn.init.normal_(m.weight, std=0.02)
            if isinstance(m, nn.Linear) and m.bias is not None:
                nn.init.zeros_(m.bias)

    def n_params(self) -> int:
        return sum(p.numel() for p in self.parameters())

    # ------------------------------------------------------------------ tokens
    def condition(self, boards: torch.Tensor, pieces: torch.Tensor,
                  next_pieces: torch.Tensor, channels_last: bool = False) -> torch.Tensor:
        """``boards (B,20,10)`` float, ``pieces, next_pieces (B,)`` long -> ``(B, d)``
        (token 0 before its positional embedding). ``channels_last``: run the convolutions
        in that memory layout (the same function; for one board, as at inference, the
        CPU's channels-last kernel is the faster one for the second convolution)."""
        x = boards.unsqueeze(1)
        if channels_last:
            x = x.contiguous(memory_format=torch.channels_last)
        h = F.relu(self.conv2(F.relu(self.conv1(x))))
        h = F.max_pool2d(h, 2).flatten(1)
        e = torch.cat([h, self.cond_piece_emb(pieces), self.cond_piece_emb(next_pieces)], dim=1)
        return self.cond(e)

    def _check_horizon(self, n: int) -> None:
        if n > self.cfg.horizon:
            raise ValueError(f"plan length {n} exceeds the model's horizon {self.cfg.horizon}")

    def forward(self, boards: torch.Tensor, pieces: torch.Tensor, next_pieces: torch.Tensor,
                plan_pieces: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
        """Teacher-forced logits ``(B, Hp, 40)``; ``[:, h-1]`` are the logits of ``a_h``.

        ``boards (B,20,10)`` float; ``pieces, next_pieces (B,)``; ``plan_pieces (B,Hp)``
        the piece each position places (``[:,0]`` = pieces and ``[:,1]`` = next_pieces in
        real data); ``actions (B,Hp)`` the plan: token h's input is ``actions[:, h-2]``
        (BOS at h = 1), so ``actions[:, -1]`` is never read. ``Hp <= cfg.horizon``.
        """
        b, hp = plan_pieces.shape
        self._check_horizon(hp)
        plan_pieces, actions = plan_pieces.long(), actions.long()
        prev = torch.cat([torch.full((b, 1), BOS, dtype=torch.long, device=actions.device),
                          actions[:, : hp - 1]], dim=1)
        tok = self.piece_emb(plan_pieces) + self.prev_emb(prev)  # (B, Hp, d)
        cond = self.condition(boards, pieces.long(), next_pieces.long())
        x = torch.cat([cond.unsqueeze(1), tok], dim=1) + self.pos_emb[: hp + 1]
        x = self.drop(x)
        for blk in self.blocks:
            x = blk(x)
        return self.head(self.ln_f(x[:, 1:]))

    # ------------------------------------------------------------------ cached inference
    def _begin(self, board, piece, next_piece, capacity):
        """Inputs of ``start`` as tensors on the parameters' device, the cache's weights
        and its empty storage (there too)."""
        dev, dtype = self.pos_emb.device, self.pos_emb.dtype
        if isinstance(board, np.ndarray) and board.ndim == 2:
            board = torch.from_numpy(T.unpack_rows(board).astype(np.float32))
        board = torch.as_tensor(board, dtype=dtype, device=dev)
        b = board.shape[0]
        pieces = torch.as_tensor(piece, dtype=torch.long, device=dev).reshape(-1).expand(b)
        nexts = torch.as_tensor(next_piece, dtype=torch.long, device=dev).reshape(-1).expand(b)
        cap = self.cfg.horizon + 1 if capacity is None else int(capacity)
        if not 1 <= cap <= self.cfg.horizon + 1:
            raise ValueError(f"cache capacity {cap} must be in 1..{self.cfg.horizon + 1} "
                             f"(horizon {self.cfg.horizon} + the condition token)")
        weights = (tuple(blk.step_weights() for blk in self.blocks),
                   self.piece_emb.weight, self.prev_emb.weight, self.pos_emb,
                   self.ln_f.weight, self.ln_f.bias, self.ln_f.eps, self.head.weight.t(),
                   self.head.bias)
        rows = torch.empty((cap, len(self.blocks), b, 2 * self.cfg.d_model), device=dev,
                           dtype=dtype)
        return board, pieces, nexts, cap, weights, rows

    @torch.inference_mode()
    def start(self, board: np.ndarray | torch.Tensor, piece: int | np.ndarray | torch.Tensor,
              next_piece: int | np.ndarray | torch.Tensor,
              capacity: int | None = None) -> KVCache:
        """Run the condition token through every layer: a cache of length 1.

        ``board``: row masks ``(B,20)`` int numpy (the engine's form) or a float board
        ``(B,20,10)``; B = 1 for a decision. ``piece``, ``next_piece``: ints or ``(B,)``.
        ``capacity``: the longest sequence the cache will hold (tokens 0..H for a plan of
        length H, so ``H + 1``); default ``horizon + 1``. The inputs may be CPU arrays or
        tensors: they are moved to the parameters' device, where the cache lives.
        """
        board, pieces, nexts, _, weights, rows = self._begin(board, piece, next_piece, capacity)
        x = self.condition(board, pieces, nexts, channels_last=True) + self.pos_emb[0]
        step = self.block_step
        for i, blk in enumerate(self.blocks):
            x = step(x, None, rows[:, i], 0, blk.n_heads, blk.hd, weights[0][i])
        return KVCache(None, rows, 1, weights)

    @torch.inference_mode()
    def start_first(self, board: np.ndarray | torch.Tensor,
                    piece: int | np.ndarray | torch.Tensor,
                    next_piece: int | np.ndarray | torch.Tensor,
                    capacity: int | None = None) -> tuple[KVCache, torch.Tensor]:
        """``start`` and then ``step(cache, piece, BOS)``, in one pass over both tokens.

        Returns the cache (length 2, on the parameters' device) and the first
        placement's logits ``(B, 40)``, a CPU float32 tensor. The same numbers as the two
        calls (within float rounding), for one pass of per-op overhead instead of two:
        every decision begins this way.
        """
        board, pieces, nexts, cap, weights, rows = self._begin(board, piece, next_piece,
                                                               capacity)
        if cap < 2:
            raise ValueError(f"start_first needs a cache capacity of at least 2 (got {cap})")
        cond = self.condition(board, pieces, nexts, channels_last=True)
        first = self.piece_emb(pieces) + self.prev_emb.weight[BOS]
        x = torch.stack([cond, first], dim=1) + self.pos_emb[:2]  # (B, 2, d)
        for i, blk in enumerate(self.blocks):
            x = blk.prefill(x, rows[:, i], weights[0][i])
        return KVCache(None, rows, 2, weights), self.head(self.ln_f(x[:, -1])).float().cpu()

    @torch.inference_mode()
    def step(self, cache: KVCache, pieces: torch.Tensor | np.ndarray,
             prev_actions: torch.Tensor | np.ndarray) -> torch.Tensor:
        """Append one placement token per row and return its logits ``(B, 40)``: a CPU
        float32 tensor (``pieces`` and ``prev_actions`` may be on the CPU: they are moved
        to the cache's device).

        The token at position ``h = cache.length`` (placement h) is
        ``piece_emb[pieces] + prev_emb[prev_actions] + pos_emb[h]``, ``pieces (B,)`` the
        piece placed at h, ``prev_actions (B,)`` the action a_{h-1} (``BOS`` at h = 1).
        ``cache`` is extended in place (its length grows by one). Only the new token's
        projections and MLP are computed; the logits equal ``forward``'s at h (fp32,
        within float rounding). The parameters are those ``start`` gathered (the same
        tensors as the model's unless a module was replaced since).
        """
        t = cache.length
        if t >= cache.capacity:
            raise ValueError(f"cache is full ({cache.capacity} tokens: plan length "
                             f"{cache.capacity - 1})")
        blocks_w, piece_w, prev_w, pos, lnw, lnb, lne, head_w, head_b = cache.weights
        dev = cache.rows.device
        pieces = torch.as_tensor(pieces, dtype=torch.long, device=dev)
        prev = torch.as_tensor(prev_actions, dtype=torch.long, device=dev)
        x = torch.embedding(piece_w, pieces).add_(torch.embedding(prev_w, prev)).add_(pos[t])
        shared, rows = cache.shared, cache.rows
        step = self.block_step
        for i, blk in enumerate(self.blocks):
            x = step(x, None if shared is None else shared[:, i], rows[:, i], t, blk.n_heads,
                     blk.hd, blocks_w[i])
        cache.length = t + 1
        x = torch.layer_norm(x, (x.shape[1],), lnw, lnb, lne)
        return torch.addmm(head_b, x, head_w).float().cpu()


def inference_copy(model: PlanModelV2, precision: str, compile: bool = False) -> PlanModelV2:
    """The model a planner decodes with: ``model`` itself for eager fp32 (the reference),
    else a copy: in ``bf16`` an eval-mode copy whose parameters (and so its KV cache and
    every step's arithmetic) are bfloat16, the logits back as float32; with ``compile``
    one whose one-token steps run through ``CompiledStep`` (the parameters shared)."""
    import copy

    if precision not in ("fp32", "bf16"):
        raise ValueError(f"unknown precision {precision!r} (fp32, bf16)")
    out = model if precision == "fp32" else copy.deepcopy(model).to(torch.bfloat16).eval()
    if compile:
        out = copy.copy(out)  # a new module object over the same parameters and layers
        out.block_step = CompiledStep()
    return out


# ---------------------------------------------------------------------------- training
def v2_loss(model: PlanModelV2, boards: torch.Tensor, pieces: torch.Tensor,
            next_pieces: torch.Tensor, plan_pieces: torch.Tensor, actions: torch.Tensor,
            valid: torch.Tensor, feasible: torch.Tensor) -> torch.Tensor:
    """Feasibility-masked teacher-forcing cross-entropy, mean over valid positions.

    Shapes as ``PlanModelV2.forward``; ``valid (B,H)`` bool (padded positions never
    enter), ``feasible (B,H,40)`` bool (``window_feasibility``): the logits of infeasible
    actions are set to ``NEG`` (-1e9, not -inf) before the softmax, so the model spends
    no probability mass on them and is not taught to avoid what the mask removes anyway.
    """
    logits = model(boards, pieces, next_pieces, plan_pieces, actions)
    logits = torch.where(feasible.to(logits.device), logits, NEG)
    sel = valid.to(logits.device)
    if not bool(sel.any()):
        return logits.sum() * 0.0  # no valid position: zero, with a graph for backward
    return F.cross_entropy(logits[sel], actions.long()[sel])


def window_feasibility(board_rows: np.ndarray, plan_pieces: np.ndarray, actions: np.ndarray,
                       valid: np.ndarray, chunk: int = 65536) -> np.ndarray:
    """The feasible-action mask at every position of N training windows, ``(N, H, 40)``.

    ``board_rows (N,20)`` int row masks of each window's start board (``T.pack_rows`` of
    the dataset's boards), ``plan_pieces, actions, valid (N,H)``. The teacher's actions are
    replayed from the start board by the engine (``engine.replay_plans``, batched over
    windows, a loop over H): position h's mask is ``valid_mask_rows`` of the board after
    positions < h for piece ``plan_pieces[:, h]``. Positions from the first one not
    ``valid`` on (the padding after an episode's end), or after the window's game ended
    (DESIGN §1: a row-0 top-out, or no feasible action for the next piece), are all True
    (they never enter the loss). A valid teacher action that is infeasible means the data
    does not match the engine: ``ValueError``. Windows are processed ``chunk`` at a time to
    bound the engine's temporaries.
    """
    rows_all = np.asarray(board_rows, dtype=np.int32)
    pieces_all = np.asarray(plan_pieces, dtype=np.int64)
    actions_all = np.asarray(actions, dtype=np.int64)
    valid_all = np.asarray(valid, dtype=bool)
    n, h = pieces_all.shape
    if rows_all.shape != (n, T.ROWS) or actions_all.shape != (n, h) or valid_all.shape != (n, h):
        raise ValueError(f"window_feasibility: board_rows {rows_all.shape}, plan_pieces "
                         f"{pieces_all.shape}, actions {actions_all.shape} and valid "
                         f"{valid_all.shape} do not describe the same (N, H) windows")
    out = np.ones((n, h, T.N_ACTIONS), dtype=bool)
    for s in range(0, n, chunk):
        e = min(n, s + chunk)
        plans = np.where(valid_all[s:e], actions_all[s:e], -1)  # -1: the plan ends there
        rep = T.replay_plans(rows_all[s:e], plans, pieces_all[s:e], masks=out[s:e])
        bad = ~rep.usable
        if bad.any():  # the first infeasible position, then the first window there
            j = int(rep.placements[bad].min())
            w = s + int(np.flatnonzero(bad & (rep.placements == j))[0])
            raise ValueError(f"window {w}: the teacher's action {int(actions_all[w, j])} "
                             f"at position {j} is infeasible for piece "
                             f"{int(pieces_all[w, j])}; the data does not match the engine")
    return out


@torch.no_grad()
def first_action_metrics(model: PlanModelV2, boards: torch.Tensor, pieces: torch.Tensor,
                         next_pieces: torch.Tensor, actions: torch.Tensor,
                         feasible: torch.Tensor | np.ndarray | None = None,
                         batch_size: int = 2048) -> dict[str, float]:
    """Held-out quality of the first action (the one the planner plays), batch-wise.

    ``boards (N,20,10)`` float, ``pieces, next_pieces (N,)``, ``actions (N,H)`` or
    ``(N,)``: the teacher's first action is ``actions[:, 0]``. ``feasible``: ``(N,40)``
    or ``(N,H,40)`` bool (position 0 is used); None computes it from the boards. Only
    token 1 is run (causal: the first action's logits need no later token).

    Returns ``n``; ``accuracy`` (argmax under the feasibility mask == teacher);
    ``accuracy_unmasked`` (plain argmax); ``top1``, ``top5``, ``top10`` (the teacher's
    action among the k most likely feasible actions); ``nll`` (mean masked
    cross-entropy of the teacher's action). The model's train/eval mode is restored.
    """
    first = torch.as_tensor(actions).long()
    first = first[:, 0] if first.dim() == 2 else first
    n = first.shape[0]
    if feasible is None:
        rows = T.pack_rows(np.asarray(torch.as_tensor(boards) > 0.5))
        feasible = T.valid_mask_rows(rows, np.asarray(torch.as_tensor(pieces)))
    feasible = torch.as_tensor(np.asarray(feasible), dtype=torch.bool)
    feasible = feasible[:, 0] if feasible.dim() == 3 else feasible
    was_training = model.training
    model.eval()
    dev = model.pos_emb.device  # the model runs there; the metrics are counted on the CPU
    sums = dict.fromkeys(("accuracy", "accuracy_unmasked", "top1", "top5", "top10", "nll"), 0.0)
    try:
        for s in range(0, n, batch_size):
            e = min(n, s + batch_size)
            p = torch.as_tensor(pieces[s:e]).long().to(dev)
            logits = model(torch.as_tensor(boards[s:e], dtype=torch.float32).to(dev), p,
                           torch.as_tensor(next_pieces[s:e]).long().to(dev), p[:, None],
                           first[s:e, None].to(dev))[:, 0].cpu()
            masked = torch.where(feasible[s:e], logits, NEG)
            target = first[s:e]
            sums["accuracy"] += float((masked.argmax(1) == target).sum())
            sums["accuracy_unmasked"] += float((logits.argmax(1) == target).sum())
            # rank of the teacher's action among the feasible ones (0 = most likely)
            rank = (masked > masked.gather(1, target[:, None])).sum(1)
            for k in (1, 5, 10):
                sums[f"top{k}"] += float((rank < k).sum())
            sums["nll"] += float(F.cross_entropy(masked, target, reduction="sum"))
    finally:
        model.train(was_training)
    return {"n": float(n), **{k: v / max(n, 1) for k, v in sums.items()}}


# ---------------------------------------------------------------------------- checkpoints
def save_plan_model_v2(model: PlanModelV2, path: str | Path, train: dict[str, Any],
                       dataset_sha256: str | None) -> None:
    """Write the checkpoint (``checkpoints.save_checkpoint``: atomic, canonical header);
    the metadata carries the config, so ``load_plan_model_v2`` needs nothing else."""
    save_checkpoint(model, path, "denoiser", CHECKPOINT_FORMAT, asdict(model.cfg), train,
                    extra={"dataset_sha256": dataset_sha256 or "",
                           "horizon": str(model.cfg.horizon), "arch": ARCH_NAME})


def load_plan_model_v2(path: str | Path) -> PlanModelV2:
    """Rebuild the model from the file alone (eval mode); refuse anything that is not a
    v2 denoiser checkpoint with one line (``checkpoints.CheckpointError``)."""
    meta = read_metadata(path, "denoiser")
    check_format(meta, path, "denoiser", {CHECKPOINT_FORMAT: f"v2 ({ARCHITECTURE})"})
    cfg = parse_config(PlanModelV2Config, meta, path, "denoiser")
    return load_weights(PlanModelV2(cfg), path, "denoiser", ARCHITECTURE)
