"""The floor of a decision: the least time its network passes can take on this CPU.

``floor_ms = sum over the decision's passes of FLOPs(pass) / rate(pass's shape)``:

* FLOPs come from the checkpoint's own shapes (every ``nn.Linear`` and ``nn.Conv2d`` of
  the model, read from its modules) and the tokens the decision actually ran: the
  causal planner counts its token rows per position (``StageTimer.count``), the maskgit
  runner its unique rows per pass. A block's linears run once per token; attention adds
  ``4 d`` FLOPs per key per token per layer (scores and the weighted sum); the
  condition's convolutions and its linear run once per board; the heads once per token.
* The rate is what this CPU sustains on those shapes, measured in the same run: the
  blocks' matrix products alone (``F.linear`` at the model's (in, out) pairs, random
  data, one thread), at each pass's token count rounded up to a power of two (the rate
  grows with the row count, so rounding up can only lower the floor), in fp32 and bf16.

Nothing else (LayerNorm, GELU, softmax, sampling, the engine, the rerank) is counted, so
a real decision can only be slower: ``ms / floor_ms`` says how far it is from the
arithmetic this CPU must do for it.
"""

from __future__ import annotations

import time
from collections.abc import Iterable, Mapping

import torch
import torch.nn.functional as F
from torch import nn

from ..game import engine as T

RATE_SECONDS = 0.08
"""Seconds each (token count, precision) product set is timed for its rate."""
DTYPES = {"fp32": torch.float32, "bf16": torch.bfloat16}


class Shapes:
    """The FLOP counts of one plan model, read from its modules."""

    def __init__(self, model: nn.Module):
        blocks = model.blocks
        self.n_layers = len(blocks)
        self.block_linears = [(m.in_features, m.out_features) for m in blocks[0].modules()
                              if isinstance(m, nn.Linear)]
        self.d = self.block_linears[0][0]
        self.per_board = 0  # the condition: convolutions (same padding) and its linear
        self.per_token_heads = 0
        for name, m in model.named_modules():
            if name.startswith("blocks"):
                continue
            if isinstance(m, nn.Conv2d):
                k = m.kernel_size[0] * m.kernel_size[1]
                self.per_board += 2 * m.out_channels * m.in_channels * k * T.ROWS * T.COLS
            elif isinstance(m, nn.Linear):
                flops = 2 * m.in_features * m.out_features
                if name.startswith("cond"):
                    self.per_board += flops
                else:
                    self.per_token_heads += flops
        self.per_token_blocks = 2 * self.n_layers * sum(i * o for i, o in self.block_linears)

    def token_flops(self, keys: float) -> float:
        """FLOPs of one token that attends to ``keys`` positions (blocks and heads)."""
        return self.per_token_blocks + 4 * self.d * keys * self.n_layers + self.per_token_heads

    def causal_flops(self, rows: Mapping[int, float], boards: float = 1.0) -> float:
        """A causal decision: ``rows[t]`` token rows at position t (t + 1 keys each)."""
        return boards * self.per_board + sum(n * self.token_flops(t + 1) for t, n in rows.items())

    def maskgit_flops(self, rows: float, horizon: int, boards: float = 1.0) -> float:
        """A maskgit decision: ``rows`` sequence rows in all, each of ``horizon + 1``
        tokens attending to all of them."""
        return boards * self.per_board + rows * (horizon + 1) * self.token_flops(horizon + 1)


def bucket(tokens: float) -> int:
    """The power of two at or above ``tokens`` (at least 1)."""
    n = 1
    while n < tokens:
        n *= 2
    return n


def gemm_seconds(shapes: Shapes, tokens: int, dtype: torch.dtype,
                 seconds: float = RATE_SECONDS) -> float:
    """Seconds of one layer's matrix products on ``tokens`` rows (sustained, one call)."""
    gen = torch.Generator().manual_seed(0)
    sets = [(torch.randn(tokens, i, generator=gen).to(dtype),
             torch.randn(o, i, generator=gen).to(dtype) * 0.05,
             torch.randn(o, generator=gen).to(dtype)) for i, o in shapes.block_linears]
    with torch.inference_mode():
        for _ in range(3):
            for x, w, b in sets:
                F.linear(x, w, b)
        n, t0 = 0, time.perf_counter()
        while True:
            for x, w, b in sets:
                F.linear(x, w, b)
            n += 1
            elapsed = time.perf_counter() - t0
            if elapsed >= seconds:
                return elapsed / n


def rates(shapes: Shapes, token_counts: Iterable[float], precisions: Iterable[str] = DTYPES,
          seconds: float = RATE_SECONDS) -> dict[str, dict[int, float]]:
    """FLOP/s of the blocks' products per precision and token bucket."""
    buckets = sorted({bucket(t) for t in token_counts if t > 0})
    out: dict[str, dict[int, float]] = {}
    for name in precisions:
        out[name] = {}
        for n in buckets:
            flops = 2 * n * sum(i * o for i, o in shapes.block_linears)
            out[name][n] = flops / gemm_seconds(shapes, n, DTYPES[name], seconds)
    return out


def floor_ms(passes: Iterable[tuple[float, float]], rate: Mapping[int, float]) -> float:
    """``passes``: ``(tokens, FLOPs)`` of each pass; ``rate``: FLOP/s per token bucket."""
    return sum(flops / rate[bucket(tokens)] for tokens, flops in passes if tokens > 0) * 1e3
