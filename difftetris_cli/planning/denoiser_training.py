"""Denoiser training, shared by every architecture: ``DenoiserTrainConfig`` (every option of
``difftetris train-denoiser``), the held-out split by episode and the one training loop.

Each architecture's own objective and tensors are in its ``training`` module
(``maskgit.training``, ``causal.training``), reached through its record's ``train``.
The loop reports through ``TrainHooks`` (progress and per-epoch metrics), so it knows
nothing of the registry or the terminal.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from ..errors import OptionError, check_choice, check_float, check_int
from ..game import seeds
from .device import DEFAULT_DEVICE, DEVICES


def _default_model() -> Any:
    from .maskgit.model import DenoiserConfig

    return DenoiserConfig()


@dataclass
class DenoiserTrainConfig:
    """Every option of ``difftetris train-denoiser`` (the registry stores it whole); the
    architecture is ``model``, an instance of the arch's own config dataclass."""

    data: str = "data/teacher.npz"
    out: str = "data/denoiser.safetensors"
    arch: str = "maskgit"
    """The architecture (``planning.architectures``; the shipped names v1 and v2 name theirs;
    checked by ``architectures.architecture``, which ``train-denoiser`` asks first)."""
    epochs: int = 10
    batch_size: int = 256
    lr: float = 3e-4
    weight_decay: float = 0.01
    grad_clip: float = 1.0
    val_frac: float = 0.05
    warmup_steps: int = 200
    """Linear learning-rate warm-up (optimizer steps), then cosine decay to 0."""
    seed: int = 0
    threads: int = 0
    device: str = DEFAULT_DEVICE
    """Where the model and its batches live (``planning.device.DEVICES``); the checkpoint
    is written from CPU tensors either way. Only cpu is bit-reproducible."""
    max_minutes: float | None = None
    init: str | None = None
    horizon: int | None = None
    """Model horizon; None: the dataset's window length."""
    model: Any = field(default_factory=_default_model)

    def validate(self) -> None:
        """One ``OptionError`` per bad option (before any file or run row is written)."""
        for name in ("epochs", "batch_size"):
            check_int(name, getattr(self, name), 1, 2**31 - 1)
        check_int("warmup_steps", self.warmup_steps, 0, 2**31 - 1)
        check_int("seed", self.seed, 0)
        check_int("threads", self.threads, 0, 1024)
        check_choice("device", self.device, DEVICES)
        if self.horizon is not None:
            check_int("horizon", self.horizon, 1, 64)
        check_float("lr", self.lr, 0.0, lo_open=True)
        check_float("weight_decay", self.weight_decay, 0.0)
        check_float("grad_clip", self.grad_clip, 0.0, lo_open=True)
        check_float("val_frac", self.val_frac, 0.0, 1.0, hi_open=True)
        if self.max_minutes is not None:
            check_float("max_minutes", self.max_minutes, 0.0, lo_open=True)
        m = self.model
        for name, hi in (("d_model", 4096), ("n_layers", 64), ("n_heads", 64), ("d_ff", 16384)):
            check_int(name, getattr(m, name), 1, hi)
        if m.d_model % m.n_heads:
            raise OptionError("heads", f"{m.n_heads} does not divide d_model {m.d_model}")
        check_float("dropout", m.dropout, 0.0, 1.0, hi_open=True)




@dataclass
class TrainHooks:
    """How the loop reports: ``progress(done, total, info)`` as it goes and
    ``metrics(epoch, row)`` once per epoch (the registry's ``metrics`` table)."""

    progress: Callable[[int, int, str], None] = lambda done, total, info: None
    metrics: Callable[[int, dict[str, float]], None] = lambda epoch, row: None


@dataclass
class TrainedModel:
    """What an architecture's ``train`` returns: the model, its per-epoch history and the
    sizes of its training and held-out splits."""

    model: Any
    history: list[dict[str, float]]
    n_train: int
    n_val: int


def split_by_episode(episode_ids: np.ndarray, val_frac: float, seed: int):
    eps = np.unique(episode_ids)
    rng = np.random.default_rng([seed, seeds.DENOISER_SPLIT])
    n_val = int(round(len(eps) * val_frac)) if val_frac > 0 else 0
    if val_frac > 0 and len(eps) > 1:
        n_val = max(1, min(n_val, len(eps) - 1))
    val_eps = set(rng.permutation(eps)[:n_val].tolist())
    is_val = np.isin(episode_ids, list(val_eps))
    return np.flatnonzero(~is_val), np.flatnonzero(is_val)



def fit(cfg: DenoiserTrainConfig, model, train: list, hooks: TrainHooks, t0: float,
        loss: Callable, validate: Callable[[], dict[str, float]], shown: tuple[str, ...],
        gen, has_val: bool) -> list[dict[str, float]]:
    """The denoisers' shared loop: AdamW, linear warm-up then cosine decay, shuffled
    batches from ``gen``, gradient clipping, per-epoch metrics (``validate()`` when there
    is a held-out split) to ``hooks``; ``max_minutes`` stops after a whole epoch (so a
    run it stops depends on the machine's speed). ``loss(batch)`` is the architecture's
    objective. Returns the history; each row's ``seconds`` (since ``t0``) goes to the
    registry's metrics and the sidecar, never into the checkpoint
    (``checkpoints.reproducible_train``)."""
    import torch

    device = next(model.parameters()).device
    opt = torch.optim.AdamW(model.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    n = len(train[0])
    steps_per_epoch = (n + cfg.batch_size - 1) // cfg.batch_size
    total = steps_per_epoch * cfg.epochs

    def lr_factor(s: int) -> float:  # linear warm-up, then cosine decay to 0
        warm = min(1.0, (s + 1) / max(1, cfg.warmup_steps))
        return warm * 0.5 * (1 + math.cos(math.pi * min(s, total) / total))

    sched = torch.optim.lr_scheduler.LambdaLR(opt, lr_factor)
    history: list[dict[str, float]] = []
    step = 0
    hooks.progress(0, total, "")
    for epoch in range(cfg.epochs):
        model.train()
        perm = torch.randperm(n, generator=gen)
        run_loss, seen = 0.0, 0
        for s in range(steps_per_epoch):
            idx = perm[s * cfg.batch_size:(s + 1) * cfg.batch_size]
            value = loss([t[idx].to(device) for t in train])
            opt.zero_grad(set_to_none=True)
            value.backward()
            torch.nn.utils.clip_grad_norm_(model.parameters(), cfg.grad_clip)
            opt.step()
            sched.step()
            step += 1
            run_loss += float(value.detach()) * len(idx)
            seen += len(idx)
            if step % 20 == 0:
                hooks.progress(step, total, f"epoch {epoch + 1} loss {run_loss / seen:.3f}")
        row = {"epoch": epoch + 1, "train_loss": run_loss / max(1, seen),
               "seconds": time.perf_counter() - t0}
        if has_val:
            row |= validate()
        history.append(row)
        hooks.metrics(epoch + 1, {k: v for k, v in row.items() if k != "epoch"})
        hooks.progress(step, total, " ".join(f"{k} {v:.3f}" for k, v in row.items()
                                             if k in shown))
        if cfg.max_minutes and (time.perf_counter() - t0) > 60 * cfg.max_minutes:
            break
    return history
