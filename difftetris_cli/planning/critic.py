"""The DQN critic of DESIGN.md §6: Q-network, (double) DQN training, greedy planner.

One file in the spirit of CleanRL's ``dqn.py``: ``DQNConfig`` (architecture) and
``DQNTrainConfig`` (every hyperparameter, with its default) drive everything;
``train_dqn`` is the whole loop, read top to bottom: vectorised training games,
a numpy replay ring buffer, epsilon-greedy over *feasible* actions, a target
network, double-DQN targets whose max runs over the next state's feasible
actions only, Huber loss, Adam, gradient clipping.

Rows of the board are ``(B, 20)`` int row masks as in ``tetris`` (bit ``c`` is
column ``c``); the network sees them as ``(B, 1, 20, 10)`` float boards.
Action id ``a = r * 10 + x``.

Checkpoints are safetensors (no pickle). Their metadata holds ``kind = "dqn"``,
the ``DQNConfig`` as JSON (``config``) and the training options (``train``), so
``load_dqn`` rebuilds the network without guessing and refuses anything else
with a one-line ``UserError``.
"""

from __future__ import annotations

import copy
import json
import math
import os
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field, fields
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from ..errors import UserError
from ..game import engine as T
from ..planning.base import Decision, PlanState, decision_regret

CHECKPOINT_KIND = "dqn"
CHECKPOINT_FORMAT = "1"
REWARDS = ("env", "shaped")
HEADS = ("column", "dense")
TRAIN_SEED_OFFSET = 1_000_000
"""Training episode ``i`` of seed ``s`` is game episode ``i`` of run seed ``s + TRAIN_SEED_OFFSET``
(``tetris.episode_rng``), so the critic never trains on the piece sequences of an evaluation
run with a small seed."""

NO_MOVE_VALUE = float(np.finfo(np.float32).min)
"""``DQNCritic.values`` of a board on which the piece has no feasible action (a dead board):
the most negative finite float32, below every live board's value, and not ``-inf`` so that
comparisons and sums stay NaN-free. Rerankers should leave such rows out of any z-scoring."""

SHAPED_LINE_REWARD = np.array([0.0, 2.0, 6.0, 15.0, 40.0])
"""The original code's shaped reward for 0..4 cleared lines (DESIGN §6)."""
TOP_OUT_REWARD = -10.0


# ============================================================================ the network
@dataclass
class DQNConfig:
    """Architecture of the Q-network (stored whole in every checkpoint).

    * trunk: ``len(conv_channels)`` 3x3 convolutions (padding 1, ReLU) over the 20x10 board;
    * ``row_channels`` > 0: a full-width (1x10) convolution summarises every row (how full
      it is, where its gaps are) and is broadcast back over the row, so that column
      features can see line clears;
    * ``head = "column"``: a full-height (20x1) convolution gives ``col_channels`` features
      per column; the pieces' embeddings are added to them; two 1-D convolutions across
      columns give, for every piece type, the Q-value of rotation ``r`` at left column
      ``x`` from columns ``x-1 .. x+4`` (the same weights at every ``x``), the current
      piece selects its 4 x 10 block, and a global MLP over all columns adds a
      state value (dueling-style);
    * ``head = "dense"``: flatten, concatenate the embeddings, an MLP to the 40 outputs.
    """

    conv_channels: tuple[int, ...] = (8,)
    row_channels: int = 4
    col_channels: int = 64
    piece_emb: int = 16
    hidden: int = 128
    head: str = "column"

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d["conv_channels"] = list(self.conv_channels)
        return d

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> DQNConfig:
        names = {f.name for f in fields(cls)}
        unknown = sorted(set(d) - names)
        if unknown:
            raise ValueError(f"unknown DQNConfig fields {unknown}")
        d = dict(d)
        if "conv_channels" in d:
            d["conv_channels"] = tuple(int(c) for c in d["conv_channels"])
        return cls(**d)


def rows_to_boards(rows: np.ndarray) -> torch.Tensor:
    """``(B, 20)`` int row masks -> ``(B, 1, 20, 10)`` float32 tensor (1 = filled)."""
    rows = np.asarray(rows, dtype=np.int32)
    cells = (rows[:, :, None] >> np.arange(T.COLS, dtype=np.int32)) & 1
    return torch.from_numpy(cells.astype(np.float32)[:, None])


class QNetwork(nn.Module):
    """``forward(boards (B,1,20,10) float, pieces (B,), next_pieces (B,)) -> (B, 40)`` Q."""

    def __init__(self, config: DQNConfig | None = None):
        super().__init__()
        cfg = config or DQNConfig()
        if cfg.head not in HEADS:
            raise ValueError(f"head must be one of {HEADS} (got {cfg.head!r})")
        if not cfg.conv_channels:
            raise ValueError("conv_channels must name at least one convolution")
        self.config = cfg
        layers: list[nn.Module] = []
        c_in = 1
        for c in cfg.conv_channels:
            layers += [nn.Conv2d(c_in, c, 3, padding=1), nn.ReLU()]
            c_in = c
        self.trunk = nn.Sequential(*layers)
        self.row_conv = (nn.Conv2d(c_in, cfg.row_channels, (1, T.COLS))
                         if cfg.row_channels > 0 else None)
        c_map = c_in + max(cfg.row_channels, 0)
        self.piece_emb = nn.Embedding(T.N_PIECES, cfg.piece_emb)
        if cfg.head == "column":
            f = cfg.col_channels
            self.col_conv = nn.Conv2d(c_map, f, (T.ROWS, 1))
            self.cond = nn.Linear(2 * cfg.piece_emb, f)
            self.across = nn.Conv1d(f, f, 3, padding=1)
            # Q[p, r, x] from columns x .. x+3 of the `across` features (right-padded).
            self.q_head = nn.Conv1d(f, T.N_PIECES * 4, 4)
            self.value = nn.Sequential(nn.Linear(f * T.COLS, cfg.hidden), nn.ReLU(),
                                       nn.Linear(cfg.hidden, 1))
        else:
            self.mlp = nn.Sequential(
                nn.Linear(c_map * T.ROWS * T.COLS + 2 * cfg.piece_emb, cfg.hidden), nn.ReLU(),
                nn.Linear(cfg.hidden, T.N_ACTIONS))

    def forward(self, boards: torch.Tensor, pieces: torch.Tensor,
                next_pieces: torch.Tensor) -> torch.Tensor:
        h = self.trunk(boards)  # (B, C, 20, 10)
        if self.row_conv is not None:
            rows = F.relu(self.row_conv(h))  # (B, R, 20, 1)
            h = torch.cat([h, rows.expand(-1, -1, -1, T.COLS)], dim=1)
        emb = torch.cat([self.piece_emb(pieces), self.piece_emb(next_pieces)], dim=1)
        if self.config.head == "dense":
            return self.mlp(torch.cat([h.flatten(1), emb], dim=1))
        cols = self.col_conv(h).squeeze(2)  # (B, F, 10)
        cols = F.relu(cols + self.cond(emb)[:, :, None])
        cols = F.relu(self.across(cols))
        q_all = self.q_head(F.pad(cols, (0, 3)))  # (B, 7*4, 10)
        b = boards.shape[0]
        q_all = q_all.view(b, T.N_PIECES, 4 * T.COLS)
        q = q_all[torch.arange(b), pieces]  # (B, 40): rotation-major, a = r*10 + x
        return q + self.value(cols.flatten(1))


def masked_argmax(q: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """Argmax of ``q`` over ``True`` entries of ``mask`` (ties to the lowest id), ``(B,)``.
    Rows with no ``True`` entry give 0."""
    return np.argmax(np.where(mask, q, -np.inf), axis=1)


# ============================================================================ checkpoints
def save_dqn(net: QNetwork, path: str | os.PathLike, train: dict[str, Any] | None = None) -> None:
    """Write ``net`` as safetensors with ``kind``, ``config`` and ``train`` metadata.

    The file depends only on the weights and the options (no timestamps, no run id), so
    the same training run writes the same bytes. Written to a temporary file first.
    """
    from safetensors.torch import save

    path = Path(path)
    meta = {"kind": CHECKPOINT_KIND, "format": CHECKPOINT_FORMAT,
            "config": json.dumps(net.config.to_dict(), sort_keys=True),
            "train": json.dumps(train or {}, sort_keys=True)}
    tensors = {k: v.detach().contiguous().cpu() for k, v in net.state_dict().items()}
    blob = _canonical_header(save(tensors, metadata=meta))
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_bytes(blob)
    os.replace(tmp, path)


def _canonical_header(blob: bytes) -> bytes:
    """Rewrite a safetensors header with sorted keys: the library writes the metadata in
    hash order, which would give the same weights a different sha256 on every save."""
    n = int.from_bytes(blob[:8], "little")
    header = json.loads(blob[8:8 + n])
    text = json.dumps(header, sort_keys=True, separators=(",", ":")).encode()
    text += b" " * (-len(text) % 8)  # the format aligns the data section to 8 bytes
    return len(text).to_bytes(8, "little") + text + blob[8 + n:]


def read_dqn_metadata(path: str | os.PathLike) -> dict[str, str]:
    """The metadata of a dqn checkpoint; ``UserError`` if it is not a readable one."""
    from safetensors import safe_open

    p = Path(path)
    if not p.is_file():
        raise UserError(f"critic checkpoint {p} does not exist (train one with "
                        "`difftetris train-dqn` or pass --dqn PATH)")
    try:
        with safe_open(str(p), framework="pt") as f:
            meta = f.metadata() or {}
    except Exception as exc:  # safetensors raises several types for a bad header
        raise UserError(f"critic checkpoint {p} is not a readable safetensors file "
                        f"(truncated or corrupt: {str(exc).splitlines()[0][:80]})") from None
    kind = meta.get("kind")
    if kind != CHECKPOINT_KIND:
        what = f"a {kind!r} checkpoint" if kind else "a safetensors file without a 'kind'"
        raise UserError(f"critic checkpoint {p} is {what}, not a DQN critic ('dqn'); "
                        "pass a file written by `difftetris train-dqn`")
    return meta


def load_dqn(path: str | os.PathLike) -> QNetwork:
    """Rebuild the Q-network a checkpoint describes (eval mode, CPU).

    Raises ``UserError`` (one line) for a missing, truncated or corrupt file, a file of
    another kind, or weights that do not match the stored architecture.
    """
    from safetensors.torch import load_file

    p = Path(path)
    meta = read_dqn_metadata(p)
    try:
        config = DQNConfig.from_dict(json.loads(meta["config"]))
        net = QNetwork(config)
    except (KeyError, ValueError, TypeError) as exc:
        raise UserError(f"critic checkpoint {p} has an unusable architecture in its "
                        f"metadata ({exc})") from None
    try:
        state = load_file(str(p))
    except Exception as exc:
        raise UserError(f"critic checkpoint {p} is truncated or corrupt "
                        f"({str(exc).splitlines()[0][:80]})") from None
    try:
        net.load_state_dict(state, strict=True)
    except RuntimeError as exc:
        first = str(exc).replace("\n", " ").replace("\t", "")[:160]
        raise UserError(f"critic checkpoint {p} does not match its architecture "
                        f"({first})") from None
    net.eval()
    return net


# ============================================================================ critic API
class DQNCritic:
    """A loaded Q-network as a batched critic for rerankers (numpy in, numpy out).

    Every call is one forward pass over the whole batch, under ``torch.no_grad``.
    """

    def __init__(self, net: QNetwork):
        self.net = net.eval()

    @classmethod
    def from_path(cls, path: str | os.PathLike) -> DQNCritic:
        return cls(load_dqn(path))

    def q_values(self, rows: np.ndarray, pieces: np.ndarray,
                 next_pieces: np.ndarray) -> np.ndarray:
        """``rows (B,20)`` int, ``pieces (B,)``, ``next_pieces (B,)`` -> ``(B, 40)`` float32
        raw Q-values (infeasible actions included, unmasked)."""
        rows = np.asarray(rows)
        if rows.shape[0] == 0:
            return np.zeros((0, T.N_ACTIONS), dtype=np.float32)
        with torch.no_grad():
            q = self.net(rows_to_boards(rows),
                         torch.as_tensor(np.ascontiguousarray(pieces, dtype=np.int64)),
                         torch.as_tensor(np.ascontiguousarray(next_pieces, dtype=np.int64)))
        return q.numpy().astype(np.float32, copy=False)

    def values(self, rows: np.ndarray, pieces: np.ndarray,
               next_pieces: np.ndarray) -> np.ndarray:
        """``V(b) = max over feasible a of Q(b, c, n; a)``, ``(B,)`` float32.

        Feasibility is ``tetris.valid_mask_rows(rows, pieces)``; an infeasible action's Q
        never enters the max. A row with no feasible action (a dead board) gets
        ``NO_MOVE_VALUE`` (the most negative finite float32), below every live row.
        """
        q = self.q_values(rows, pieces, next_pieces)
        mask = T.valid_mask_rows(np.asarray(rows, dtype=np.int32), np.asarray(pieces))
        v = np.where(mask, q, -np.inf).max(axis=1, initial=-np.inf)
        return np.where(mask.any(axis=1), v, NO_MOVE_VALUE).astype(np.float32)


# ============================================================================ training config
@dataclass
class DQNTrainConfig:
    """Every option of ``difftetris train-dqn`` (the registry stores it whole).

    ``steps`` counts environment transitions (placements) over all parallel games.
    """

    steps: int = 250_000
    num_envs: int = 16
    replay_size: int = 100_000
    batch_size: int = 64
    gamma: float = 0.9
    lr: float = 1e-3
    lr_final: float = 1e-4
    eps_start: float = 1.0
    eps_end: float = 0.02
    eps_fraction: float = 0.1
    learning_starts: int = 5_000
    train_frequency: int = 4
    target_sync: int = 1_000
    double_dqn: bool = True
    huber_delta: float = 1.0
    grad_clip: float = 10.0
    reward: str = "shaped"
    max_steps: int = 500
    seed: int = 0
    threads: int = 1
    metrics_interval: int = 10_000
    model: DQNConfig = field(default_factory=DQNConfig)
    out: str | None = None

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d["model"] = self.model.to_dict()
        return d

    def validate(self) -> None:
        """One ``UserError`` per bad option (no file is touched)."""
        for name in ("steps", "num_envs", "replay_size", "batch_size", "train_frequency",
                     "target_sync", "max_steps", "threads", "metrics_interval"):
            v = getattr(self, name)
            if not isinstance(v, int) or v <= 0:
                raise UserError(f"--{name.replace('_', '-')} must be a positive integer "
                                f"(got {v})")
        if self.learning_starts < 0:
            raise UserError(f"--learning-starts must be >= 0 (got {self.learning_starts})")
        if self.batch_size > self.replay_size:
            raise UserError(f"--batch-size {self.batch_size} exceeds --replay-size "
                            f"{self.replay_size}")
        if not 0.0 <= self.gamma < 1.0:
            raise UserError(f"--gamma must be in [0, 1) (got {self.gamma})")
        if not self.lr > 0 or not self.lr_final > 0:
            raise UserError("--lr and --lr-final must be > 0")
        for name in ("eps_start", "eps_end"):
            if not 0.0 <= getattr(self, name) <= 1.0:
                raise UserError(f"--{name.replace('_', '-')} must be in [0, 1]")
        if not 0.0 < self.eps_fraction <= 1.0:
            raise UserError(f"--eps-fraction must be in (0, 1] (got {self.eps_fraction})")
        if not self.huber_delta > 0 or not self.grad_clip > 0:
            raise UserError("--huber-delta and --grad-clip must be > 0")
        if self.reward not in REWARDS:
            raise UserError(f"--reward must be one of {', '.join(REWARDS)} "
                            f"(got {self.reward!r})")
        if self.model.head not in HEADS:
            raise UserError(f"--head must be one of {', '.join(HEADS)} "
                            f"(got {self.model.head!r})")
        if not self.model.conv_channels or min(self.model.conv_channels) <= 0:
            raise UserError("--conv-channels must be positive integers, e.g. 32,32")
        if min(self.model.col_channels, self.model.piece_emb, self.model.hidden) <= 0:
            raise UserError("--col-channels, --piece-emb and --hidden must be positive")
        if self.model.row_channels < 0:
            raise UserError("--row-channels must be >= 0")


# ============================================================================ replay buffer
class ReplayBuffer:
    """A numpy ring buffer of transitions; the oldest is overwritten once full.

    Boards are stored as int16 row masks. ``next_mask`` is the feasibility of the next
    state's piece (all False at a game over), so the bootstrap max never sees an
    infeasible action.
    """

    def __init__(self, capacity: int):
        self.capacity = int(capacity)
        n = self.capacity
        self.rows = np.zeros((n, T.ROWS), dtype=np.int16)
        self.piece = np.zeros(n, dtype=np.int8)
        self.next_piece = np.zeros(n, dtype=np.int8)
        self.action = np.zeros(n, dtype=np.int64)
        self.reward = np.zeros(n, dtype=np.float32)
        self.next_rows = np.zeros((n, T.ROWS), dtype=np.int16)
        self.next_next_piece = np.zeros(n, dtype=np.int8)
        self.next_mask = np.zeros((n, T.N_ACTIONS), dtype=bool)
        self.terminal = np.zeros(n, dtype=bool)
        self.pos = 0  # where the next transition goes
        self.size = 0

    def __len__(self) -> int:
        return self.size

    def add(self, rows: np.ndarray, piece: np.ndarray, next_piece: np.ndarray,
            action: np.ndarray, reward: np.ndarray, next_rows: np.ndarray,
            next_next_piece: np.ndarray, next_mask: np.ndarray, terminal: np.ndarray) -> None:
        """Append a batch of ``B`` transitions (``B`` may exceed the free space: it wraps).

        The next state's pieces are ``(next_piece, next_next_piece)``.
        """
        b = len(action)
        if b > self.capacity:  # only the newest `capacity` survive
            sl = slice(b - self.capacity, b)
            args = [np.asarray(a)[sl] for a in (rows, piece, next_piece, action, reward,
                                                next_rows, next_next_piece, next_mask,
                                                terminal)]
            return self.add(*args)
        idx = (self.pos + np.arange(b)) % self.capacity
        self.rows[idx] = rows
        self.piece[idx] = piece
        self.next_piece[idx] = next_piece
        self.action[idx] = action
        self.reward[idx] = reward
        self.next_rows[idx] = next_rows
        self.next_next_piece[idx] = next_next_piece
        self.next_mask[idx] = next_mask
        self.terminal[idx] = terminal
        self.pos = int((self.pos + b) % self.capacity)
        self.size = min(self.size + b, self.capacity)
        return None

    def sample(self, batch_size: int, rng: np.random.Generator) -> dict[str, np.ndarray]:
        """``batch_size`` transitions drawn uniformly with replacement."""
        if self.size == 0:
            raise ValueError("cannot sample from an empty replay buffer")
        idx = rng.integers(0, self.size, size=batch_size)
        return {"rows": self.rows[idx].astype(np.int32), "piece": self.piece[idx],
                "next_piece": self.next_piece[idx], "action": self.action[idx],
                "reward": self.reward[idx], "next_rows": self.next_rows[idx].astype(np.int32),
                "next_next_piece": self.next_next_piece[idx],
                "next_mask": self.next_mask[idx], "terminal": self.terminal[idx]}


# ============================================================================ training games
class TrainGames:
    """``n`` section-1 games played side by side, restarted as they end.

    Game ``i`` (0, 1, 2, ... in the order games start) is ``tetris.TetrisGame(seed +
    TRAIN_SEED_OFFSET, i)``: same rules, same piece order, same environment reward; the
    ``shaped`` reward is DESIGN §6's. A game reaching ``max_steps`` placements is
    *truncated*, not terminal: its last transition still bootstraps.
    """

    def __init__(self, n: int, seed: int, max_steps: int, reward: str = "env"):
        self.n, self.seed, self.max_steps, self.reward_kind = n, seed, max_steps, reward
        self.rows = np.zeros((n, T.ROWS), dtype=np.int32)
        self.piece = np.zeros(n, dtype=np.int64)
        self.next_piece = np.zeros(n, dtype=np.int64)
        self.steps = np.zeros(n, dtype=np.int64)
        self.score = np.zeros(n, dtype=np.int64)
        self.rngs: list[np.random.Generator] = [np.random.default_rng(0)] * n
        self.started = 0
        for i in range(n):
            self._reset(i)

    def _reset(self, i: int) -> None:
        rng = T.episode_rng(self.seed + TRAIN_SEED_OFFSET, self.started)
        self.started += 1
        self.rngs[i] = rng
        self.rows[i] = 0
        self.piece[i] = int(rng.integers(T.N_PIECES))
        self.next_piece[i] = int(rng.integers(T.N_PIECES))
        self.steps[i] = 0
        self.score[i] = 0

    def valid_mask(self) -> np.ndarray:
        return T.valid_mask_rows(self.rows, self.piece)

    def step(self, actions: np.ndarray) -> dict[str, np.ndarray]:
        """Play one feasible action in every game; restart the finished ones.

        Returns the transition arrays (``reward``, ``next_rows``, ``next_piece``,
        ``next_next_piece``, ``next_mask``, ``terminal``) and ``finished``: a list of
        ``(score, steps)`` of the games that ended on this step.
        """
        before = self.rows
        after, lines, over = T.place_rows(before, self.piece, actions)
        points = T.POINTS[lines]
        new_piece = self.next_piece.copy()
        new_next = np.array([int(r.integers(T.N_PIECES)) for r in self.rngs], dtype=np.int64)
        next_mask = T.valid_mask_rows(after, new_piece)
        terminal = over | ~next_mask.any(axis=1)
        if self.reward_kind == "env":
            reward = points + 0.2 + TOP_OUT_REWARD * terminal
        else:
            reward = shaped_reward(before, after, lines, terminal)
        next_mask = next_mask & ~terminal[:, None]
        self.rows, self.piece, self.next_piece = after, new_piece, new_next
        self.steps += 1
        self.score += points
        out = {"reward": reward.astype(np.float32), "next_rows": after.copy(),
               "next_piece": new_piece.copy(), "next_next_piece": new_next.copy(),
               "next_mask": next_mask, "terminal": terminal.copy()}
        finished = []
        for i in np.flatnonzero(terminal | (self.steps >= self.max_steps)):
            finished.append((int(self.score[i]), int(self.steps[i])))
            self._reset(int(i))
        out["finished"] = finished
        return out


def shaped_reward(before: np.ndarray, after: np.ndarray, lines: np.ndarray,
                  terminal: np.ndarray) -> np.ndarray:
    """DESIGN §6 (the original code's): ``{1:2, 2:6, 3:15, 4:40}[lines] - 2 d(holes)
    - 0.05 d(height) - 0.02 d(bump)``, plus -10 on a top-out, ``(B,)`` float64."""
    h0, he0, b0, _ = T.features_rows(before)
    h1, he1, b1, _ = T.features_rows(after)
    r = (SHAPED_LINE_REWARD[lines] - 2.0 * (h1 - h0) - 0.05 * (he1 - he0)
         - 0.02 * (b1 - b0))
    return r + TOP_OUT_REWARD * np.asarray(terminal, dtype=np.float64)


# ============================================================================ the DQN update
def td_target(reward: torch.Tensor, next_q_target: torch.Tensor, next_mask: torch.Tensor,
              terminal: torch.Tensor, gamma: float,
              next_q_online: torch.Tensor | None = None) -> torch.Tensor:
    """``y = r + gamma * (1 - terminal) * Q_target(s', a*)``, shapes ``(B,)`` and ``(B, 40)``.

    ``a*`` is the argmax over the next state's *feasible* actions (``next_mask``) of the
    online network's Q (double DQN) or of the target network's Q (``next_q_online`` None);
    an infeasible action's Q never enters. Terminal rows and rows with no feasible next
    action bootstrap nothing.
    """
    select = next_q_target if next_q_online is None else next_q_online
    masked = select.masked_fill(~next_mask, -math.inf)
    best = masked.argmax(dim=1, keepdim=True)
    boot = next_q_target.gather(1, best).squeeze(1)
    alive = next_mask.any(dim=1) & ~terminal
    boot = torch.where(alive, boot, torch.zeros_like(boot))
    return reward + gamma * boot


def epsilon_at(cfg: DQNTrainConfig, step: int) -> float:
    """Linear decay from ``eps_start`` to ``eps_end`` over ``eps_fraction * steps``."""
    span = max(1.0, cfg.eps_fraction * cfg.steps)
    frac = min(1.0, step / span)
    return cfg.eps_start + frac * (cfg.eps_end - cfg.eps_start)


def lr_at(cfg: DQNTrainConfig, step: int) -> float:
    """Linear decay from ``lr`` (early, larger) to ``lr_final`` over training."""
    frac = min(1.0, step / max(1, cfg.steps))
    return cfg.lr + frac * (cfg.lr_final - cfg.lr)


def sync_target(target: QNetwork, online: QNetwork) -> None:
    """Hard target update: copy the online weights into the target network."""
    target.load_state_dict(online.state_dict())


def _batch_tensors(batch: dict[str, np.ndarray]) -> dict[str, torch.Tensor]:
    return {
        "boards": rows_to_boards(batch["rows"]),
        "piece": torch.from_numpy(batch["piece"].astype(np.int64)),
        "next_piece": torch.from_numpy(batch["next_piece"].astype(np.int64)),
        "action": torch.from_numpy(batch["action"]),
        "reward": torch.from_numpy(batch["reward"]),
        "next_boards": rows_to_boards(batch["next_rows"]),
        "next_next_piece": torch.from_numpy(batch["next_next_piece"].astype(np.int64)),
        "next_mask": torch.from_numpy(batch["next_mask"]),
        "terminal": torch.from_numpy(batch["terminal"]),
    }


def dqn_loss(online: QNetwork, target: QNetwork, batch: dict[str, torch.Tensor],
             gamma: float, double_dqn: bool, huber_delta: float
             ) -> tuple[torch.Tensor, torch.Tensor]:
    """Huber TD loss of one batch; returns ``(loss, Q(s, a) of the batch)``."""
    q = online(batch["boards"], batch["piece"], batch["next_piece"])
    q_sa = q.gather(1, batch["action"][:, None]).squeeze(1)
    with torch.no_grad():
        nb, np_, nnp = batch["next_boards"], batch["next_piece"], batch["next_next_piece"]
        q_next_t = target(nb, np_, nnp)
        q_next_o = online(nb, np_, nnp) if double_dqn else None
        y = td_target(batch["reward"], q_next_t, batch["next_mask"], batch["terminal"], gamma,
                      q_next_o)
    return F.huber_loss(q_sa, y, delta=huber_delta), q_sa.detach()


ProgressFn = Callable[[int, str], None]


def train_dqn(cfg: DQNTrainConfig, registry=None, run_id: str | None = None,
              progress: ProgressFn | None = None) -> dict[str, Any]:
    """Train a critic by (double) DQN; save it to ``cfg.out`` if set; return metrics.

    ``registry.add_metrics(run_id, transitions, {...})`` receives, every
    ``metrics_interval`` transitions: ``loss``, ``q_mean`` (mean Q(s, a) of the trained
    batches), ``episode_score`` and ``episode_length`` (means over the training games
    that ended in the interval, when any did), ``episodes``, ``epsilon`` and ``lr``.
    ``progress(transitions_done, info)`` is called every few hundred transitions.

    Deterministic for a seed on CPU: torch and numpy are seeded from ``cfg.seed``,
    the games' pieces come from ``tetris.episode_rng`` and one thread is the default.
    The returned dict holds the last interval's metrics, ``transitions``, ``updates``,
    ``episodes``, the mean score/length of the last 100 training games and ``seconds``.
    """
    cfg.validate()
    torch.set_num_threads(cfg.threads)
    torch.manual_seed(cfg.seed)
    rng = np.random.default_rng([cfg.seed, 0xD0])
    t0 = time.perf_counter()

    online = QNetwork(cfg.model)
    target = copy.deepcopy(online)
    target.eval()
    optimizer = torch.optim.Adam(online.parameters(), lr=cfg.lr)
    buffer = ReplayBuffer(cfg.replay_size)
    games = TrainGames(cfg.num_envs, cfg.seed, cfg.max_steps, cfg.reward)

    transitions = updates = 0
    update_credit = 0.0
    next_report = cfg.metrics_interval
    losses: list[float] = []
    q_means: list[float] = []
    finished: list[tuple[int, int]] = []
    all_finished: list[tuple[int, int]] = []
    last: dict[str, float] = {}
    info = ""
    iterations = 0

    while transitions < cfg.steps:
        # ---- act: epsilon-greedy over feasible actions only
        eps = epsilon_at(cfg, transitions)
        mask = games.valid_mask()
        with torch.no_grad():
            q = online(rows_to_boards(games.rows), torch.from_numpy(games.piece),
                       torch.from_numpy(games.next_piece)).numpy()
        greedy = masked_argmax(q, mask)
        random_feasible = masked_argmax(rng.random(mask.shape), mask)  # uniform over mask
        explore = rng.random(games.n) < eps
        actions = np.where(explore, random_feasible, greedy)
        rows, piece, next_piece = games.rows.copy(), games.piece.copy(), games.next_piece.copy()
        step = games.step(actions)
        buffer.add(rows, piece, next_piece, actions, step["reward"], step["next_rows"],
                   step["next_next_piece"], step["next_mask"], step["terminal"])
        finished += step["finished"]
        transitions += games.n
        iterations += 1

        # ---- learn: one gradient step per `train_frequency` transitions
        if transitions >= cfg.learning_starts and len(buffer) >= cfg.batch_size:
            update_credit += games.n / cfg.train_frequency
            while update_credit >= 1.0:
                update_credit -= 1.0
                for group in optimizer.param_groups:
                    group["lr"] = lr_at(cfg, transitions)
                batch = _batch_tensors(buffer.sample(cfg.batch_size, rng))
                loss, q_sa = dqn_loss(online, target, batch, cfg.gamma, cfg.double_dqn,
                                      cfg.huber_delta)
                optimizer.zero_grad(set_to_none=True)
                loss.backward()
                nn.utils.clip_grad_norm_(online.parameters(), cfg.grad_clip)
                optimizer.step()
                updates += 1
                losses.append(float(loss.detach()))
                q_means.append(float(q_sa.mean()))
                if updates % cfg.target_sync == 0:
                    sync_target(target, online)

        # ---- report
        if transitions >= next_report or transitions >= cfg.steps:
            next_report += cfg.metrics_interval
            all_finished += finished
            last = {"epsilon": eps, "lr": lr_at(cfg, transitions),
                    "episodes": float(len(all_finished)), "updates": float(updates)}
            if losses:
                last["loss"] = float(np.mean(losses))
                last["q_mean"] = float(np.mean(q_means))
            if finished:
                last["episode_score"] = float(np.mean([s for s, _ in finished]))
                last["episode_length"] = float(np.mean([n for _, n in finished]))
            if registry is not None and run_id is not None:
                registry.add_metrics(run_id, transitions, last)
            info = (f"score {last.get('episode_score', 0.0):6.1f}  "
                    f"len {last.get('episode_length', 0.0):5.0f}  eps {eps:.2f}")
            losses, q_means, finished = [], [], []
            if progress is not None:
                progress(min(transitions, cfg.steps), info)
        elif progress is not None and iterations % 32 == 0:
            progress(transitions, info)

    recent = all_finished[-100:]
    result: dict[str, Any] = {
        **last,
        "transitions": transitions, "updates": updates, "episodes": len(all_finished),
        "recent_score": float(np.mean([s for s, _ in recent])) if recent else 0.0,
        "recent_length": float(np.mean([n for _, n in recent])) if recent else 0.0,
        "seconds": round(time.perf_counter() - t0, 1),
    }
    if cfg.out is not None:
        save_dqn(online, cfg.out, train=_train_meta(cfg))
        result["out"] = cfg.out
    return result


def _train_meta(cfg: DQNTrainConfig) -> dict[str, Any]:
    """The options stored in the checkpoint (the output path is left out: same run, same
    bytes wherever it is written)."""
    d = cfg.to_dict()
    d.pop("out", None)
    return d


# ============================================================================ greedy planner
class DQNPlanner:
    """The critic as a greedy policy: play ``argmax`` over feasible actions of Q(b, c, n).

    The candidates of a decision are the 40 actions: ``rollout_scores`` is the section-2
    heuristic score of each feasible one-step placement (a placement that tops out, or
    leaves the next piece with no feasible move, counts as a death), ``-inf`` for an
    infeasible one; ``dqn_values`` the 40 Q-values (``-inf`` for infeasible); ``chosen``
    the action id (ties to the lowest id).
    """

    def __init__(self, critic: DQNCritic, death_penalty: float = T.DEFAULT_DEATH_PENALTY):
        self.critic = critic
        self.death_penalty = death_penalty

    @classmethod
    def from_config(cls, cfg) -> DQNPlanner:
        from .. import weights

        return cls(DQNCritic.from_path(cfg.dqn or weights.default_dqn_path()),
                   cfg.death_penalty)

    def start_episode(self, seed: int, episode: int) -> None:  # greedy: no randomness
        return None

    def plan(self, state: PlanState) -> Decision:
        t0 = time.perf_counter()
        rows = np.asarray(state.rows, dtype=np.int32).reshape(1, T.ROWS)
        mask = T.valid_mask_rows(rows, np.array([state.piece]))[0]
        q = self.critic.q_values(rows, np.array([state.piece]), np.array([state.next_piece]))[0]
        dqn_values = np.where(mask, q, -np.inf).astype(np.float32)
        feasible = np.flatnonzero(mask)
        rollout = np.full(T.N_ACTIONS, -np.inf, dtype=np.float32)
        if feasible.size:
            action = int(np.argmax(dqn_values))
            base = np.repeat(rows, feasible.size, axis=0)
            after, lines, over = T.place_rows(base, np.full(feasible.size, state.piece),
                                              feasible)
            stuck = ~T.valid_mask_rows(after, np.full(feasible.size, state.next_piece)).any(1)
            rollout[feasible] = T.heuristic_score_rows(after, lines, over | stuck,
                                                       self.death_penalty)
        else:  # cannot happen in a live game (no feasible move is a game over)
            action = 0
        latency = (time.perf_counter() - t0) * 1e3
        return Decision(
            action=action, chosen=action, n_usable=int(feasible.size),
            masked_fraction=float(1.0 - feasible.size / T.N_ACTIONS), rollout_scores=rollout,
            dqn_values=dqn_values, regret=decision_regret(rollout, action), latency_ms=latency,
        )
