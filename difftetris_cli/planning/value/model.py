"""The learned value of the future: ``V(board, c, n)``, the game's points still to come.

``V(b, c, n)`` estimates the points of the next ``ValueConfig.steps`` placements (the
placement of c included) when the planner that made the training games plays on from
board ``b`` with current piece c and next piece n; a game that ends forfeits the rest of
the window (it scores 0 from there). It is a truncated Monte-Carlo return in the game's
own points (DESIGN §1), not a discounted one: its every target is exact from recorded
games (no bootstrap), it reads as "points in the next N placements", and it stays in the
currency of the points counted along a plan (docs/horizon.md says why N).

The network: the board's ``game.value_features`` (clamped to the training set's range and
standardised by its mean and spread, all stored as buffers) through an MLP whose 49
outputs are V for every (c, n) pair, so one forward pass values a leaf for every piece
pair; ``afterstate``
averages the 49 (the value of a leaf whose next two pieces are not known yet, i.e. the 7
pieces enumerated for each unknown piece). ``ValueModel`` is the batched numpy wrapper
the planners call: K x M leaves in one call.

Checkpoints use ``planning.checkpoints`` (kind ``value``, format ``difftetris-value-1``).
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from typing import Any, ClassVar

import numpy as np
import torch
from torch import nn

from ...game import engine as T
from ...game.value_features import N_FEATURES, value_features
from ..checkpoints import TupleFieldsConfig, load_network, save_checkpoint
from ..device import module_device

CHECKPOINT_KIND = "value"
CHECKPOINT_FORMAT = "difftetris-value-1"
N_PAIRS = T.N_PIECES * T.N_PIECES
DEFAULT_STEPS = 40
"""The return's window: 40 placements fill 160 cells, four tetrises' worth (a tetris
takes 10 placements), long enough to see a well pay and short enough that the targets of
2000-placement games are many and their variance moderate."""


@dataclass
class ValueConfig(TupleFieldsConfig):
    """The value network's architecture and its return (stored whole in the checkpoint)."""

    TUPLE_FIELDS: ClassVar[tuple[str, ...]] = ("hidden",)
    steps: int = DEFAULT_STEPS
    """The return's window N: points of the next N placements."""
    hidden: tuple[int, ...] = (128, 128)
    n_features: int = N_FEATURES


class ValueNet(nn.Module):
    """``forward(features (B, F) float32) -> (B, 49)``: V for every (c, n), ``7 c + n``."""

    def __init__(self, config: ValueConfig | None = None):
        super().__init__()
        cfg = config or ValueConfig()
        if cfg.steps < 1 or not cfg.hidden or min(cfg.hidden) < 1:
            raise ValueError("steps must be >= 1 and hidden name at least one positive width")
        if cfg.n_features != N_FEATURES:
            raise ValueError(f"n_features {cfg.n_features} is not this version's "
                             f"{N_FEATURES} board features")
        self.config = cfg
        self.register_buffer("mean", torch.zeros(cfg.n_features))
        self.register_buffer("scale", torch.ones(cfg.n_features))
        self.register_buffer("low", torch.full((cfg.n_features,), -float(1 << 20)))
        self.register_buffer("high", torch.full((cfg.n_features,), float(1 << 20)))
        self.register_buffer("target_scale", torch.ones(()))
        layers: list[nn.Module] = []
        width = cfg.n_features
        for h in cfg.hidden:
            layers += [nn.Linear(width, h), nn.ReLU()]
            width = h
        layers.append(nn.Linear(width, N_PAIRS))
        self.mlp = nn.Sequential(*layers)

    def forward(self, features: torch.Tensor) -> torch.Tensor:
        # a board beyond what the games showed (more holes, a taller stack) is valued as
        # the nearest board they showed: the MLP never extrapolates, which a search over
        # candidates would otherwise seek out (a 52-hole board valued at 750 points)
        z = (torch.clamp(features, self.low, self.high) - self.mean) / self.scale
        return self.mlp(z) * self.target_scale


# ============================================================================ checkpoints
def save_value(net: ValueNet, path: str | os.PathLike, train: dict[str, Any] | None = None,
               extra: dict[str, str] | None = None) -> None:
    """Write ``net`` atomically and canonically (the same weights and options, the same
    bytes)."""
    save_checkpoint(net, path, CHECKPOINT_KIND, CHECKPOINT_FORMAT, net.config.to_dict(), train,
                    extra)


def load_value_net(path: str | os.PathLike) -> ValueNet:
    """The value network a checkpoint describes (eval mode, CPU); one-line
    ``CheckpointError`` for a missing, corrupt or foreign file."""
    return load_network(path, CHECKPOINT_KIND, CHECKPOINT_FORMAT, ValueConfig, ValueNet)


def load_value(path: str | os.PathLike, device: str | torch.device = "cpu") -> ValueModel:
    return ValueModel(load_value_net(path).to(device))


# ============================================================================ batched API
class ValueModel:
    """A loaded ``ValueNet`` for the planners: numpy in, float64 numpy out, one forward
    pass per call under ``torch.no_grad`` (inputs moved to the network's device)."""

    def __init__(self, net: ValueNet):
        self.net = net.eval()
        self.steps = net.config.steps

    def pair_values(self, rows: np.ndarray) -> np.ndarray:
        """``rows (B, 20)`` -> ``(B, 7, 7)`` float64: V(b, c, n) for every piece pair."""
        rows = np.asarray(rows).reshape(-1, T.ROWS)
        if rows.shape[0] == 0:
            return np.zeros((0, T.N_PIECES, T.N_PIECES))
        feats = torch.from_numpy(value_features(rows)).to(module_device(self.net))
        with torch.no_grad():
            v = self.net(feats)
        return v.cpu().numpy().astype(np.float64).reshape(-1, T.N_PIECES, T.N_PIECES)

    def values(self, rows: np.ndarray, pieces: np.ndarray, next_pieces: np.ndarray) -> np.ndarray:
        """``V(b, c, n)`` of B boards with their pieces, ``(B,)``."""
        v = self.pair_values(rows)
        b = np.arange(v.shape[0])
        return v[b, np.asarray(pieces, np.int64), np.asarray(next_pieces, np.int64)]

    def afterstate(self, rows: np.ndarray) -> np.ndarray:
        """The value of boards whose two next pieces are unknown: the mean of V over the
        49 equally likely (c, n) pairs, ``(B,)``."""
        return self.pair_values(rows).mean(axis=(1, 2))
