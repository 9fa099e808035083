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

import json
import math
from dataclasses import asdict, dataclass, fields
from pathlib import Path
from typing import Any

import torch
import torch.nn.functional as F
from torch import nn

from .errors import UserError

ROT_MASK = 4
X_MASK = 10
CHECKPOINT_FORMAT = "difftetris-denoiser-v1"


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

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        b, t, d = x.shape
        q, k, v = self.qkv(self.ln1(x)).view(b, t, 3, self.n_heads, d // self.n_heads) \
            .permute(2, 0, 3, 1, 4)
        att = F.scaled_dot_product_attention(
            q, k, v, dropout_p=self.p_drop if self.training else 0.0)
        x = x + self.drop(self.proj(att.transpose(1, 2).reshape(b, t, d)))
        x = x + self.drop(self.fc2(self.drop(F.gelu(self.fc1(self.ln2(x))))))
        return x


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

    def encode(self, cond: torch.Tensor, rot_tokens: torch.Tensor,
               x_tokens: torch.Tensor) -> torch.Tensor:
        """Condition ``(B,d)`` (or ``(1,d)``, broadcast) and tokens ``(B,H)`` -> ``(B,H,d)``."""
        b, h = rot_tokens.shape
        act = self.rot_emb(rot_tokens) + self.x_emb(x_tokens)
        seq = torch.cat([cond.expand(b, -1).unsqueeze(1), act], dim=1) + self.pos_emb[: h + 1]
        seq = self.drop(seq)
        for blk in self.blocks:
            seq = blk(seq)
        return self.ln_f(seq[:, 1:])

    def forward(self, boards: torch.Tensor, pieces: torch.Tensor, next_pieces: torch.Tensor,
                rot_tokens: torch.Tensor, x_tokens: torch.Tensor
                ) -> tuple[torch.Tensor, torch.Tensor]:
        """Logits ``(B,H,4)`` and ``(B,H,10)``. ``H`` may be below the trained horizon."""
        if rot_tokens.shape[1] > self.cfg.horizon:
            raise UserError(f"horizon {rot_tokens.shape[1]} exceeds the denoiser's "
                            f"trained horizon {self.cfg.horizon}")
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
    """Cross-entropy on masked valid positions; padded positions never enter the loss."""
    rot, xs = actions // 10, actions % 10
    masked = random_mask(valid, generator)
    hidden = masked | ~valid  # padded positions are unknown too: feed [MASK]
    rot_in = torch.where(hidden, torch.full_like(rot, ROT_MASK), rot)
    x_in = torch.where(hidden, torch.full_like(xs, X_MASK), xs)
    l_rot, l_x = model(boards, pieces, next_pieces, rot_in, x_in)
    sel = masked
    loss = F.cross_entropy(l_rot[sel], rot[sel]) + F.cross_entropy(l_x[sel], xs[sel])
    return loss, {"masked": float(sel.sum())}


# ---------------------------------------------------------------------------- checkpoints
def save_denoiser(model: PlanDenoiser, path: str | Path, train: dict[str, Any],
                  dataset_sha256: str | None) -> None:
    from safetensors.torch import save_file

    meta = {
        "kind": "denoiser", "format": CHECKPOINT_FORMAT,
        "config": json.dumps(asdict(model.cfg)), "train": json.dumps(train, default=str),
        "dataset_sha256": dataset_sha256 or "", "horizon": str(model.cfg.horizon),
    }
    state = {k: v.detach().contiguous() for k, v in model.state_dict().items()}
    save_file(state, str(path), metadata=meta)


def read_metadata(path: str | Path, what: str = "denoiser") -> dict[str, str]:
    """The safetensors header metadata, or a one-line UserError for a bad file."""
    from safetensors import safe_open

    p = Path(path)
    if not p.is_file():
        raise UserError(f"{what} checkpoint {p} does not exist")
    try:
        with safe_open(str(p), framework="pt") as f:
            return dict(f.metadata() or {})
    except Exception as exc:
        raise UserError(f"{what} checkpoint {p} is corrupt or not a safetensors file "
                        f"({type(exc).__name__})") from None


def load_denoiser(path: str | Path) -> tuple[PlanDenoiser, dict[str, str]]:
    """Rebuild the model from the file alone; refuse anything that is not ours."""
    from safetensors.torch import load_file

    meta = read_metadata(path)
    if meta.get("kind") != "denoiser" or meta.get("format") != CHECKPOINT_FORMAT:
        kind = meta.get("kind") or "unknown"
        raise UserError(f"{path} is not a DiffTetris denoiser checkpoint (kind: {kind})")
    try:
        raw = json.loads(meta["config"])
        known = {f.name for f in fields(DenoiserConfig)}
        cfg = DenoiserConfig(**{k: v for k, v in raw.items() if k in known})
    except (KeyError, TypeError, ValueError):
        raise UserError(f"{path}: denoiser metadata has no valid config") from None
    model = PlanDenoiser(cfg)
    try:
        state = load_file(str(path))
        model.load_state_dict(state, strict=True)
    except Exception as exc:
        msg = str(exc).strip().splitlines()[0][:160]
        raise UserError(f"{path}: weights do not match the PlanDenoiser architecture "
                        f"({type(exc).__name__}: {msg})") from None
    model.eval()
    return model, meta
