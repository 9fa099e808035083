"""Training the ``causal`` architecture: teacher forcing of the plan model with a
feasibility-masked cross-entropy at every valid window position, held-out first-action
accuracy and top-k coverage per epoch (the loop is ``planning.denoiser_training.fit``)."""

from __future__ import annotations

import os
from dataclasses import replace
from typing import Any

import numpy as np

from ..denoiser_training import DenoiserTrainConfig, TrainedModel, TrainHooks, fit, split_by_episode

VAL_WINDOWS = 20_000
"""Held-out windows scored after each epoch (a fixed, spread subset when there are more)."""


def _tensors(arrays: dict[str, np.ndarray], idx: np.ndarray, horizon: int,
                feasible: np.ndarray) -> list:
    import torch

    return [
        torch.from_numpy(arrays["boards"][idx].astype(np.float32)),
        torch.from_numpy(arrays["pieces"][idx].astype(np.int64)),
        torch.from_numpy(arrays["next_pieces"][idx].astype(np.int64)),
        torch.from_numpy(arrays["plan_pieces"][idx, :horizon].astype(np.int64)),
        torch.from_numpy(arrays["actions"][idx, :horizon].astype(np.int64)),
        torch.from_numpy(arrays["valid"][idx, :horizon].astype(bool)),
        torch.from_numpy(feasible[idx, :horizon]),
    ]


def check_data(arrays: dict[str, np.ndarray], meta: dict[str, Any], path: str) -> None:
    """The causal model needs the piece of every window position (``plan_pieces``)."""
    from ...game.dataset import DatasetError

    if "plan_pieces" not in arrays:
        raise DatasetError(f"dataset {path} has no plan pieces (format "
                           f"{meta.get('format')}); the causal model needs the piece of every "
                           "window position: make the dataset again with this version's "
                           "gen-data")


def train(cfg: DenoiserTrainConfig, arrays: dict[str, np.ndarray], meta: dict[str, Any],
          horizon: int, device: Any, start: Any, hooks: TrainHooks) -> TrainedModel:
    """Teacher forcing of a ``PlanModelV2`` of ``cfg.model`` at ``horizon`` (from
    ``start``'s weights when given): AdamW with warm-up and cosine decay, held-out split
    by episode."""
    import time

    import torch

    from ...game import engine as T
    from .model import PlanModelV2, first_action_metrics, v2_loss, window_feasibility

    mcfg = replace(cfg.model, horizon=horizon)
    torch.manual_seed(cfg.seed)
    torch.set_num_threads(cfg.threads or (os.cpu_count() or 1))
    gen = torch.Generator().manual_seed(cfg.seed)
    t0 = time.perf_counter()
    rows = T.pack_rows(arrays["boards"].astype(bool)).astype(np.int32)
    feasible = window_feasibility(rows, arrays["plan_pieces"][:, :horizon],
                                  arrays["actions"][:, :horizon], arrays["valid"][:, :horizon])
    model = PlanModelV2(mcfg)  # initialised on the CPU, then moved
    if start is not None:
        model.load_state_dict(start.state_dict())
    model.to(device)
    ep_ids = arrays.get("episode", np.zeros(len(arrays["pieces"]), np.int32))
    tr_idx, va_idx = split_by_episode(ep_ids, cfg.val_frac, cfg.seed)
    if len(va_idx) > VAL_WINDOWS:
        va_idx = va_idx[np.linspace(0, len(va_idx) - 1, VAL_WINDOWS).astype(np.int64)]
    train_t = _tensors(arrays, tr_idx, horizon, feasible)
    val = _tensors(arrays, va_idx, horizon, feasible) if len(va_idx) else None
    del feasible

    def validate() -> dict[str, float]:
        model.eval()
        with torch.no_grad():
            row = {"val_loss": float(v2_loss(model, *[t.to(device) for t in val]))}
        fm = first_action_metrics(model, val[0], val[1], val[2], val[4], val[6])
        return row | {f"val_first_{k}": v for k, v in fm.items() if k != "n"}

    history = fit(
        cfg, model, train_t, hooks, t0, loss=lambda batch: v2_loss(model, *batch),
        validate=validate,
        shown=("train_loss", "val_loss", "val_first_accuracy", "val_first_top5"),
        gen=gen, has_val=val is not None)
    return TrainedModel(model, history, len(tr_idx), len(va_idx))
