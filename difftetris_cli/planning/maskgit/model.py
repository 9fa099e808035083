"""PlanDenoiser (DESIGN §4): a MaskGIT-style conditional Transformer over H placements.

Token 0 is the condition: board -> 2-layer CNN -> max-pool -> flatten (1600),
concatenated with the embeddings of the current and next piece (one 16-d table),
projected to d. Tokens 1..H are placements, ``rot_emb[r] + x_emb[x]``; index 4
(rotation) and 10 (x) are the [MASK] entries. A learned positional embedding over
H+1 positions, a pre-LayerNorm encoder (GELU, dropout), and two heads give
rotation logits (B, H, 4) and x logits (B, H, 10).

The checkpoint is a safetensors file whose metadata carries the config, the
training options and the dataset's sha256, so ``load_denoiser`` rebuilds the
model from the file alone (nanoGPT's ``model_args`` idea, without pickle).
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import torch
import torch.nn.functional as F
from torch import nn

from ..base import check_horizon
from ..checkpoints import check_format, load_weights, parse_config, read_metadata, save_checkpoint
from .spec import CHECKPOINT_FORMAT

ROT_MASK = 4
X_MASK = 10


@dataclass
class DenoiserConfig:
    horizon: int = 8
    d_model: int = 128
    n_layers: int = 4
    n_heads: int = 4
    d_ff: int = 512
    dropout: float = 0.1
    piece_dim: int = 16
    conv_channels: int = 32


def short_attention(q: torch.Tensor, k: torch.Tensor, v: torch.Tensor) -> torch.Tensor:
    """Softmax attention written out for short sequences, ``(B, heads, T, hd)`` inputs.

    With T = 9 the CPU's fused SDPA kernel spends most of its time on per-block
    overhead (about a third of a compiled bf16 forward); written as broadcast
    products and a float32 softmax, ``torch.compile`` fuses it into a few loops
    (eager, it is slower than SDPA). The same function as SDPA, not the same float
    bits: only the compiled mode uses it.
    """
    scores = (q.unsqueeze(-2) * k.unsqueeze(-3)).sum(-1, dtype=torch.float32)
    p = torch.softmax(scores * (q.shape[-1] ** -0.5), dim=-1).to(v.dtype)
    return (p.unsqueeze(-1) * v.unsqueeze(-3)).sum(-2)


class Block(nn.Module):
    """Pre-LN Transformer encoder layer (self-attention through SDPA, GELU MLP)."""

    def __init__(self, cfg: DenoiserConfig):
        super().__init__()
        d = cfg.d_model
        self.n_heads = cfg.n_heads
        self.ln1 = nn.LayerNorm(d)
        self.qkv = nn.Linear(d, 3 * d)
        self.proj = nn.Linear(d, d)
        self.ln2 = nn.LayerNorm(d)
        self.fc1 = nn.Linear(d, cfg.d_ff)
        self.fc2 = nn.Linear(cfg.d_ff, d)
        self.drop = nn.Dropout(cfg.dropout)
        self.p_drop = cfg.dropout

    def forward(self, x: torch.Tensor, short: bool = False) -> torch.Tensor:
        """``short``: ``short_attention`` instead of SDPA (the compiled mode)."""
        b, t, d = x.shape
        q, k, v = self.qkv(self.ln1(x)).view(b, t, 3, self.n_heads, d // self.n_heads) \
            .permute(2, 0, 3, 1, 4)
        if short and not self.training:
            att = short_attention(q, k, v)
        else:
            att = F.scaled_dot_product_attention(
                q, k, v, dropout_p=self.p_drop if self.training else 0.0)
        x = x + self.drop(self.proj(att.transpose(1, 2).reshape(b, t, d)))
        x = x + self.drop(self.fc2(self.drop(F.gelu(self.fc1(self.ln2(x))))))
        return x

    def forward_at(self, x: torch.Tensor, index: torch.Tensor,
                   short: bool = False) -> torch.Tensor:
        """The layer's output at the sequence positions ``index (P,)`` only, ``(B, P, d)``.

        Keys and values come from every position, queries, projection and MLP only
        from the selected ones (inference; the same function as ``forward`` there,
        though not the same float bits: the matrix products have other shapes).
        """
        b, t, d = x.shape
        nh = self.n_heads
        h = self.ln1(x)
        w, bias = self.qkv.weight, self.qkv.bias
        kv = F.linear(h, w[d:], bias[d:]).view(b, t, 2, nh, d // nh).permute(2, 0, 3, 1, 4)
        x_sel = x.index_select(1, index)
        p = x_sel.shape[1]
        q = F.linear(h.index_select(1, index), w[:d], bias[:d]) \
            .view(b, p, nh, d // nh).transpose(1, 2)
        att = (short_attention if short else F.scaled_dot_product_attention)(q, kv[0], kv[1])
        x_sel = x_sel + self.proj(att.transpose(1, 2).reshape(b, p, d))
        return x_sel + self.fc2(F.gelu(self.fc1(self.ln2(x_sel))))


class PlanDenoiser(nn.Module):
    def __init__(self, cfg: DenoiserConfig):
        super().__init__()
        self.cfg = cfg
        c = cfg.conv_channels
        self.conv1 = nn.Conv2d(1, c, 3, padding=1)
        self.conv2 = nn.Conv2d(c, c, 3, padding=1)
        self.piece_emb = nn.Embedding(7, cfg.piece_dim)
        self.cond = nn.Linear(c * 10 * 5 + 2 * cfg.piece_dim, cfg.d_model)
        self.rot_emb = nn.Embedding(5, cfg.d_model)
        self.x_emb = nn.Embedding(11, cfg.d_model)
        self.pos_emb = nn.Parameter(torch.zeros(cfg.horizon + 1, cfg.d_model))
        self.drop = nn.Dropout(cfg.dropout)
        self.blocks = nn.ModuleList(Block(cfg) for _ in range(cfg.n_layers))
        self.ln_f = nn.LayerNorm(cfg.d_model)
        self.rot_head = nn.Linear(cfg.d_model, 4)
        self.x_head = nn.Linear(cfg.d_model, 10)
        nn.init.normal_(self.pos_emb, std=0.02)

    # ------------------------------------------------------------------ pieces of the forward
    def condition(self, boards: torch.Tensor, pieces: torch.Tensor,
                  next_pieces: torch.Tensor) -> torch.Tensor:
        """``boards (B,20,10)`` float, pieces ``(B,)`` long -> condition token ``(B, d)``."""
        h = F.relu(self.conv2(F.relu(self.conv1(boards.unsqueeze(1)))))
        h = F.max_pool2d(h, 2).flatten(1)
        e = torch.cat([h, self.piece_emb(pieces), self.piece_emb(next_pieces)], dim=1)
        return self.cond(e)

    def embed(self, cond: torch.Tensor, rot_tokens: torch.Tensor,
              x_tokens: torch.Tensor) -> torch.Tensor:
        """The input sequence ``(B, H+1, d)``: condition token, then the H action tokens."""
        b, h = rot_tokens.shape
        act = self.rot_emb(rot_tokens) + self.x_emb(x_tokens)
        seq = torch.cat([cond.expand(b, -1).unsqueeze(1), act], dim=1) + self.pos_emb[: h + 1]
        return self.drop(seq)

    def encode(self, cond: torch.Tensor, rot_tokens: torch.Tensor, x_tokens: torch.Tensor,
               position: int | None = None, short: bool = False) -> torch.Tensor:
        """Condition ``(B,d)`` (or ``(1,d)``, broadcast) and tokens ``(B,H)`` -> ``(B,H,d)``.

        ``position`` given: the final features at that action position only, ``(B,d)``
        (the final LayerNorm acts row by row, so these are the same numbers). ``short``:
        attention by ``short_attention`` (the compiled mode; other float bits).
        """
        seq = self.embed(cond, rot_tokens, x_tokens)
        for blk in self.blocks:
            seq = blk(seq, short)
        dtype = self.ln_f.weight.dtype  # fp32 features even in a bf16 net (a no-op in fp32)
        if position is not None:
            return self.ln_f(seq[:, 1 + position].to(dtype))
        return self.ln_f(seq[:, 1:].to(dtype))

    def encode_at(self, cond: torch.Tensor, rot_tokens: torch.Tensor, x_tokens: torch.Tensor,
                  position: torch.Tensor, short: bool = False) -> torch.Tensor:
        """``encode`` at one action position given as a tensor ``(1,)`` long, ``(B, d)``.

        The last layer runs its queries and MLP at that position only (about a fifth
        fewer operations than ``encode``), and the position is data, not a constant, so
        one compiled graph serves every horizon step. Mathematically ``encode(...,
        position)``; not bit-identical to it (other matrix shapes), so only the
        optional fast modes use it.
        """
        seq = self.embed(cond, rot_tokens, x_tokens)
        for blk in self.blocks[:-1]:
            seq = blk(seq, short)
        z = self.blocks[-1].forward_at(seq, position + 1, short)[:, 0]
        return self.ln_f(z.to(self.ln_f.weight.dtype))

    def heads(self, z: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Rotation and x logits of features ``z (..., d)``: ``(..., 4)`` and ``(..., 10)``."""
        return self.rot_head(z), self.x_head(z)

    def forward(self, boards: torch.Tensor, pieces: torch.Tensor, next_pieces: torch.Tensor,
                rot_tokens: torch.Tensor, x_tokens: torch.Tensor
                ) -> tuple[torch.Tensor, torch.Tensor]:
        """Logits ``(B,H,4)`` and ``(B,H,10)``. ``H`` may be below the trained horizon."""
        check_horizon(rot_tokens.shape[1], self.cfg.horizon)
        z = self.encode(self.condition(boards, pieces, next_pieces), rot_tokens, x_tokens)
        return self.rot_head(z), self.x_head(z)

    def n_params(self) -> int:
        return sum(p.numel() for p in self.parameters())


# ---------------------------------------------------------------------------- training loss
def cosine_mask_counts(n_valid: torch.Tensor, generator: torch.Generator) -> torch.Tensor:
    """MaskGIT's cosine schedule: ratio cos(pi/2 u), u ~ U(0,1); at least one position."""
    u = torch.rand(n_valid.shape, generator=generator)
    ratio = torch.cos(math.pi / 2 * u)
    return torch.clamp(torch.ceil(ratio * n_valid), min=1).long().minimum(n_valid)


def random_mask(valid: torch.Tensor, generator: torch.Generator) -> torch.Tensor:
    """Mask ``count`` random valid positions per row on the cosine schedule, ``(B,H)`` bool."""
    n_valid = valid.sum(1)
    counts = cosine_mask_counts(n_valid, generator)
    noise = torch.rand(valid.shape, generator=generator)
    noise = torch.where(valid, noise, torch.full_like(noise, 2.0))  # invalid sort last
    ranks = noise.argsort(1).argsort(1)
    return (ranks < counts[:, None]) & valid


def maskgit_loss(model: PlanDenoiser, boards, pieces, next_pieces, actions, valid,
                 generator: torch.Generator) -> tuple[torch.Tensor, dict[str, float]]:
    """Cross-entropy on masked valid positions; padded positions never enter the loss.

    The masks are drawn on the CPU from ``generator`` (a CPU generator) whatever the
    batch's device, so a seed gives the same masks on every device."""
    rot, xs = actions // 10, actions % 10
    masked = random_mask(valid.cpu(), generator).to(valid.device)
    hidden = masked | ~valid  # padded positions are unknown too: feed [MASK]
    rot_in = torch.where(hidden, torch.full_like(rot, ROT_MASK), rot)
    x_in = torch.where(hidden, torch.full_like(xs, X_MASK), xs)
    l_rot, l_x = model(boards, pieces, next_pieces, rot_in, x_in)
    sel = masked
    loss = F.cross_entropy(l_rot[sel], rot[sel]) + F.cross_entropy(l_x[sel], xs[sel])
    return loss, {"masked": float(sel.sum())}


# ---------------------------------------------------------------------------- checkpoints
ARCHITECTURE = "PlanDenoiser"


def save_denoiser(model: PlanDenoiser, path: str | Path, train: dict[str, Any],
                  dataset_sha256: str | None) -> None:
    """Write the checkpoint (``checkpoints.save_checkpoint``: atomic, canonical header)."""
    save_checkpoint(model, path, "denoiser", CHECKPOINT_FORMAT, asdict(model.cfg), train,
                    extra={"dataset_sha256": dataset_sha256 or "",
                           "horizon": str(model.cfg.horizon)})


def load_denoiser(path: str | Path) -> tuple[PlanDenoiser, dict[str, str]]:
    """Rebuild the model from the file alone; refuse anything that is not a v1 denoiser."""
    meta = read_metadata(path, "denoiser")
    check_format(meta, path, "denoiser", {CHECKPOINT_FORMAT: "v1 (PlanDenoiser)"})
    cfg = parse_config(DenoiserConfig, meta, path, "denoiser")
    model = load_weights(PlanDenoiser(cfg), path, "denoiser", ARCHITECTURE)
    return model, meta
