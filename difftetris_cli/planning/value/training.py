"""Fitting ``V(b, c, n)`` by regression on Monte-Carlo returns (``ValueTrainConfig``).

The examples are recorded decisions: the board before the placement, its pieces (c, n)
and the realised points of the next ``steps`` placements (``returns``). The held-out
split is by game (a game's decisions are strongly correlated), the loss the mean squared
error of the output of the example's (c, n), AdamW with a cosine learning rate, full
determinism from ``seed`` (torch's generator for the weights and the batch order).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from typing import Any

import numpy as np

from ...errors import check_float, check_int
from ...game import engine as T
from ...game import seeds
from ...game.value_features import value_features
from .model import DEFAULT_STEPS, ValueConfig, ValueNet


@dataclass
class ValueTrainConfig:
    """Every option of ``difftetris train-value`` that changes the weights."""

    steps: int = DEFAULT_STEPS
    hidden: tuple[int, ...] = (128, 128)
    epochs: int = 30
    batch_size: int = 512
    lr: float = 2e-3
    weight_decay: float = 1e-4
    val_fraction: float = 0.15
    seed: int = 0
    threads: int = 1
    extra: dict[str, Any] = field(default_factory=dict)

    def validate(self) -> None:
        check_int("steps", self.steps, 1, 10_000)
        check_int("epochs", self.epochs, 1, 10_000)
        check_int("batch_size", self.batch_size, 1, 1 << 20)
        check_int("seed", self.seed, 0)
        check_int("threads", self.threads, 1, 1024)
        check_float("lr", self.lr, 0.0, lo_open=True)
        check_float("weight_decay", self.weight_decay, 0.0)
        check_float("val_fraction", self.val_fraction, 0.0, 0.9)
        if not self.hidden or min(self.hidden) < 1:
            from ...errors import OptionError

            raise OptionError("hidden", f"must be positive widths, e.g. 128,128 (got "
                                        f"{','.join(map(str, self.hidden))})")

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d["hidden"] = list(self.hidden)
        d.pop("extra")
        return d


def returns(points: np.ndarray, steps: int) -> np.ndarray:
    """Truncated returns of one game: ``out[t] = points[t] + ... + points[t+steps-1]``
    (fewer terms at the game's end), ``(L,)`` float64."""
    c = np.concatenate([[0.0], np.cumsum(points, dtype=np.float64)])
    end = np.minimum(np.arange(len(points)) + steps, len(points))
    return c[end] - c[:-1]


def split_games(game: np.ndarray, val_fraction: float, seed: int,
                strata: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Example indices (train, held-out), by game: a game's examples fall on one side.

    ``strata`` (per example, constant within a game; e.g. whether the game ended before
    the cap): the share is held out of each stratum apart (at least one game of a
    stratum with two or more), so the held-out games hold deaths as the training games
    do."""
    rng = np.random.default_rng([seed, seeds.VALUE_SPLIT])
    game = np.asarray(game)
    if strata is None:
        strata = np.zeros(game.shape[0], dtype=np.int64)
    held: list[np.ndarray] = []
    for s in np.unique(strata):
        games = np.unique(game[strata == s])
        n_val = int(round(len(games) * val_fraction))
        if val_fraction > 0 and len(games) > 1:
            n_val = max(1, min(n_val, len(games) - 1))
        held.append(rng.permutation(games)[:n_val])
    is_val = np.isin(game, np.concatenate(held))
    return np.flatnonzero(~is_val), np.flatnonzero(is_val)


@dataclass
class FittedValue:
    net: ValueNet
    history: list[dict[str, float]]
    train_idx: np.ndarray
    val_idx: np.ndarray
    predictions: np.ndarray  # (n,) V at every example (train and held-out)


def fit_value(cfg: ValueTrainConfig, rows: np.ndarray, pieces: np.ndarray,
              next_pieces: np.ndarray, target: np.ndarray, game: np.ndarray,
              strata: np.ndarray | None = None,
              progress: Callable[[int, int, str], None] | None = None,
              metrics: Callable[[int, dict[str, float]], None] | None = None) -> FittedValue:
    """Fit a ``ValueNet`` to ``target`` (the examples' returns); the held-out split by
    ``game`` (any per-game key), within each of ``strata`` (``split_games``). Returns the
    net, per-epoch train/held-out RMSE and V at every example."""
    import torch

    cfg.validate()
    torch.set_num_threads(cfg.threads)
    torch.manual_seed(cfg.seed)
    feats = torch.from_numpy(value_features(np.asarray(rows).reshape(-1, T.ROWS)))
    pair = torch.from_numpy(np.asarray(pieces, np.int64) * T.N_PIECES
                             + np.asarray(next_pieces, np.int64))
    y = torch.from_numpy(np.asarray(target, dtype=np.float32))
    tr, va = split_games(np.asarray(game), cfg.val_fraction, cfg.seed, strata)
    net = ValueNet(ValueConfig(steps=cfg.steps, hidden=tuple(cfg.hidden)))
    ftr = feats[tr]
    net.mean.copy_(ftr.mean(0))
    net.scale.copy_(ftr.std(0).clamp_min(1e-3))
    net.low.copy_(ftr.min(0).values)
    net.high.copy_(ftr.max(0).values)
    net.target_scale.fill_(float(max(y[tr].std().item(), 1e-3)))
    opt = torch.optim.AdamW(net.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    n = len(tr)
    per_epoch = max(1, (n + cfg.batch_size - 1) // cfg.batch_size)
    total = cfg.epochs * per_epoch
    sched = torch.optim.lr_scheduler.LambdaLR(
        opt, lambda s: 0.5 * (1 + np.cos(np.pi * min(s, total) / total)))
    gen = torch.Generator().manual_seed(cfg.seed)
    tr_t, va_t = torch.from_numpy(tr), torch.from_numpy(va)

    def rmse(idx: torch.Tensor) -> float:
        if len(idx) == 0:
            return float("nan")
        with torch.no_grad():
            out = net(feats[idx]).gather(1, pair[idx, None])[:, 0]
        return float(torch.sqrt(((out - y[idx]) ** 2).mean()))

    history: list[dict[str, float]] = []
    for epoch in range(cfg.epochs):
        net.train()
        order = tr_t[torch.randperm(n, generator=gen)]
        for b in range(per_epoch):
            idx = order[b * cfg.batch_size:(b + 1) * cfg.batch_size]
            out = net(feats[idx]).gather(1, pair[idx, None])[:, 0]
            loss = ((out - y[idx]) ** 2).mean() / net.target_scale ** 2
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            sched.step()
        net.eval()
        row = {"epoch": epoch + 1, "train_rmse": rmse(tr_t), "val_rmse": rmse(va_t)}
        history.append(row)
        if metrics is not None:
            metrics(epoch + 1, {k: v for k, v in row.items() if k != "epoch"})
        if progress is not None:
            progress(epoch + 1, cfg.epochs, f"held-out RMSE {row['val_rmse']:.1f}")
    with torch.no_grad():
        pred = net(feats).gather(1, pair[:, None])[:, 0].numpy().astype(np.float64)
    return FittedValue(net.eval(), history, tr, va, pred)
