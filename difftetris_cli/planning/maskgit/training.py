"""Training the ``maskgit`` architecture: the MaskGIT objective of DESIGN §4 on the
teacher's windows, with validation loss and first-action accuracy on the held-out episodes
(the loop is ``planning.denoiser_training.fit``)."""

from __future__ import annotations

import os
from dataclasses import replace
from typing import Any

import numpy as np

from ..denoiser_training import DenoiserTrainConfig, TrainedModel, TrainHooks, fit, split_by_episode


def _tensors(arrays: dict[str, np.ndarray], idx: np.ndarray, horizon: int):
    import torch

    return (
        torch.from_numpy(arrays["boards"][idx].astype(np.float32)),
        torch.from_numpy(arrays["pieces"][idx].astype(np.int64)),
        torch.from_numpy(arrays["next_pieces"][idx].astype(np.int64)),
        torch.from_numpy(arrays["actions"][idx, :horizon].astype(np.int64)),
        torch.from_numpy(arrays["valid"][idx, :horizon].astype(bool)),
    )


def evaluate_denoiser(model, batch, generator, batch_size: int = 1024) -> dict[str, float]:
    """Validation loss (fixed masking seed) and first-action accuracy, raw and feasible-masked."""
    import torch

    from ...game import engine as T
    from .model import ROT_MASK, X_MASK, maskgit_loss

    boards, pieces, nexts, actions, valid = batch
    dev = next(model.parameters()).device  # the passes run there, the counts on the CPU
    model.eval()
    losses, hits, hits_masked, n = [], 0, 0, len(pieces)
    with torch.no_grad():
        for s in range(0, n, batch_size):
            sl = slice(s, s + batch_size)
            part = [t[sl].to(dev) for t in batch]
            loss, _ = maskgit_loss(model, *part, generator)
            losses.append(float(loss) * len(pieces[sl]))
            b = len(pieces[sl])
            h = actions.shape[1]
            rot_in = torch.full((b, h), ROT_MASK, dtype=torch.long, device=dev)
            x_in = torch.full((b, h), X_MASK, dtype=torch.long, device=dev)
            l_rot, l_x = model(part[0], part[1], part[2], rot_in, x_in)
            joint = (l_rot[:, 0, :, None] + l_x[:, 0, None, :]).reshape(b, 40).cpu()
            hits += int((joint.argmax(1) == actions[sl, 0]).sum())
            rows = T.pack_rows(boards[sl].numpy().astype(bool))
            feas = torch.from_numpy(T.valid_mask_rows(rows, pieces[sl].numpy()))
            joint = joint.masked_fill(~feas, -1e9)
            hits_masked += int((joint.argmax(1) == actions[sl, 0]).sum())
    model.train()
    return {"val_loss": sum(losses) / max(1, n), "val_first_acc": hits / max(1, n),
            "val_first_acc_masked": hits_masked / max(1, n)}


def check_data(arrays: dict[str, np.ndarray], meta: dict[str, Any], path: str) -> None:
    """Every gen-data dataset has what the MaskGIT objective needs."""
    return None


def train(cfg: DenoiserTrainConfig, arrays: dict[str, np.ndarray], meta: dict[str, Any],
          horizon: int, device: Any, start: Any, hooks: TrainHooks) -> TrainedModel:
    """Train a ``PlanDenoiser`` of ``cfg.model`` at ``horizon`` (from ``start``'s weights
    when given) on ``arrays``; the seed fixes initialisation, split, masking and batches."""
    import time

    import torch

    from .model import PlanDenoiser, maskgit_loss

    mcfg = replace(cfg.model, horizon=horizon)
    torch.manual_seed(cfg.seed)
    torch.set_num_threads(cfg.threads or (os.cpu_count() or 1))
    gen = torch.Generator().manual_seed(cfg.seed)
    model = PlanDenoiser(mcfg)  # initialised on the CPU: the same weights on every device
    if start is not None:
        model.load_state_dict(start.state_dict())
    model.to(device)
    ep_ids = arrays.get("episode", np.zeros(len(arrays["pieces"]), np.int32))
    tr_idx, va_idx = split_by_episode(ep_ids, cfg.val_frac, cfg.seed)
    train_t = _tensors(arrays, tr_idx, horizon)
    val = _tensors(arrays, va_idx, horizon) if len(va_idx) else None
    history = fit(
        cfg, model, train_t, hooks, time.perf_counter(),
        loss=lambda batch: maskgit_loss(model, *batch, generator=gen)[0],
        validate=lambda: evaluate_denoiser(model, val, torch.Generator().manual_seed(1)),
        shown=("train_loss", "val_loss", "val_first_acc", "val_first_acc_masked"),
        gen=gen, has_val=val is not None)
    return TrainedModel(model, history, len(tr_idx), len(va_idx))
