"""The DQN critic of DESIGN.md §6: Q-network, checkpoints, batched values, greedy planner.

``DQNConfig`` (the architecture), ``QNetwork``, its checkpoints, ``DQNCritic`` (the
batched values the rerankers use) and ``DQNPlanner`` (the critic as a greedy policy).
Training is ``dqn_training``.

Rows of the board are ``(B, 20)`` int row masks as in ``game.engine`` (bit ``c`` is
column ``c``); the network sees them as ``(B, 1, 20, 10)`` float boards.
Action id ``a = r * 10 + x``.

Checkpoints are safetensors (no pickle). Their metadata holds ``kind = "dqn"``,
the ``DQNConfig`` as JSON (``config``) and the training options (``train``), so
``load_dqn`` rebuilds the network without guessing and refuses anything else
with a one-line ``CheckpointError``.
"""

from __future__ import annotations

import json
import os
import time
from dataclasses import dataclass
from typing import Any, ClassVar

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from ..game import engine as T
from .base import Decision, Plan, PlanState, decision_regret
from .checkpoints import (
    CheckpointError,
    TupleFieldsConfig,
    load_network,
    read_metadata,
    save_checkpoint,
)
from .device import module_device
from .timing import NO_TIMER

CHECKPOINT_KIND = "dqn"
CHECKPOINT_FORMAT = "1"
HEADS = ("column", "dense")

DEFAULT_CRITIC_REWARD = "shaped"
"""``train-dqn``'s default reward, and what a critic whose checkpoint names none is taken
to be trained on."""

NO_MOVE_VALUE = float(np.finfo(np.float32).min)
"""``DQNCritic.values`` of a board on which the piece has no feasible action (a dead board):
the most negative finite float32, below every live board's value, and not ``-inf`` so that
comparisons and sums stay NaN-free. Rerankers should leave such rows out of any z-scoring."""



# ============================================================================ the network
@dataclass
class DQNConfig(TupleFieldsConfig):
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
    TUPLE_FIELDS: ClassVar[tuple[str, ...]] = ("conv_channels",)



def rows_to_boards(rows: np.ndarray) -> torch.Tensor:
    """``(B, 20)`` int row masks -> ``(B, 1, 20, 10)`` float32 tensor (1 = filled)."""
    return torch.from_numpy(T.unpack_rows(np.asarray(rows)).astype(np.float32)[:, None])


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
        q = q_all[torch.arange(b, device=q_all.device), pieces]  # (B, 40): a = r*10 + x
        return q + self.value(cols.flatten(1))


def masked_argmax(q: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """Argmax of ``q`` over ``True`` entries of ``mask`` (ties to the lowest id), ``(B,)``.
    Rows with no ``True`` entry give 0."""
    return np.argmax(np.where(mask, q, -np.inf), axis=1)


# ============================================================================ checkpoints
def save_dqn(net: QNetwork, path: str | os.PathLike, train: dict[str, Any] | None = None) -> None:
    """Write ``net`` (``checkpoints.save_checkpoint``: atomic, canonical header). The file
    depends only on the weights and the options, so one training run writes one sha256."""
    save_checkpoint(net, path, CHECKPOINT_KIND, CHECKPOINT_FORMAT, net.config.to_dict(), train)


def load_dqn(path: str | os.PathLike) -> QNetwork:
    """Rebuild the Q-network a checkpoint describes (eval mode, CPU); ``CheckpointError``
    (one line) for a missing, corrupt or foreign file or weights that do not fit."""
    return load_network(path, CHECKPOINT_KIND, CHECKPOINT_FORMAT, DQNConfig, QNetwork,
                        unstated=CHECKPOINT_FORMAT)


def load_critic(path: str | os.PathLike, device: str | torch.device = "cpu") -> DQNCritic:
    """``load_dqn`` wrapped as a ``DQNCritic`` on ``device`` that knows what its values are
    returns of: the training reward (``engine.REWARDS``) and discount of its ``train``
    metadata (``shaped`` and None for a file that does not say; a bad entry is a one-line
    ``CheckpointError``)."""
    net = load_dqn(path).to(device)
    try:
        train = json.loads(read_metadata(path, CHECKPOINT_KIND).get("train") or "{}")
    except json.JSONDecodeError:
        train = None
    if not isinstance(train, dict):
        raise CheckpointError(f"critic checkpoint {path} has unreadable training options "
                              "in its metadata")
    reward = train.get("reward", DEFAULT_CRITIC_REWARD)
    if reward not in T.REWARDS:
        raise CheckpointError(f"critic checkpoint {path} was trained on an unknown reward "
                              f"{reward!r} (known: {', '.join(T.REWARDS)})")
    gamma = train.get("gamma")
    return DQNCritic(net, reward=reward,
                     gamma=float(gamma) if isinstance(gamma, (int, float)) else None)


# ============================================================================ critic API
class DQNCritic:
    """A loaded Q-network as a batched critic for rerankers (numpy in, numpy out).

    Every call is one forward pass over the whole batch, under ``torch.no_grad``, on the
    device of the network's parameters (``--device``; the inputs are moved there and the
    values come back as CPU numpy).
    """

    def __init__(self, net: QNetwork, reward: str = DEFAULT_CRITIC_REWARD,
                 gamma: float | None = None):
        self.net = net.eval()
        self.reward = reward
        """The reward (``engine.REWARDS``) whose discounted return the Q-values estimate:
        what ``--rerank mpc`` sums along a plan before adding the leaf value."""
        self.gamma = gamma
        """The discount the critic was trained with (None: not recorded)."""

    @property
    def device(self) -> torch.device:
        """Where the network's parameters are (read per call: the net may be moved)."""
        return module_device(self.net)

    def q_values(self, rows: np.ndarray, pieces: np.ndarray,
                 next_pieces: np.ndarray) -> np.ndarray:
        """``rows (B,20)`` int, ``pieces (B,)``, ``next_pieces (B,)`` -> ``(B, 40)`` float32
        raw Q-values (infeasible actions included, unmasked)."""
        rows = np.asarray(rows)
        if rows.shape[0] == 0:
            return np.zeros((0, T.N_ACTIONS), dtype=np.float32)
        dev = self.device
        with torch.no_grad():
            q = self.net(rows_to_boards(rows).to(dev),
                         torch.as_tensor(np.ascontiguousarray(pieces, dtype=np.int64), device=dev),
                         torch.as_tensor(np.ascontiguousarray(next_pieces, dtype=np.int64),
                                         device=dev))
        return q.cpu().numpy().astype(np.float32, copy=False)

    def values(self, rows: np.ndarray, pieces: np.ndarray,
               next_pieces: np.ndarray) -> np.ndarray:
        """``V(b) = max over feasible a of Q(b, c, n; a)``, ``(B,)`` float32.

        Feasibility is ``engine.valid_mask_rows(rows, pieces)``; an infeasible action's Q
        never enters the max. A row with no feasible action (a dead board) gets
        ``NO_MOVE_VALUE`` (the most negative finite float32), below every live row.
        """
        q = self.q_values(rows, pieces, next_pieces)
        mask = T.valid_mask_rows(np.asarray(rows, dtype=np.int32), np.asarray(pieces))
        v = np.where(mask, q, -np.inf).max(axis=1, initial=-np.inf)
        return np.where(mask.any(axis=1), v, NO_MOVE_VALUE).astype(np.float32)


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
        self.timer = NO_TIMER

    def start_episode(self, seed: int, episode: int) -> None:  # greedy: no randomness
        return None

    def prepare(self) -> None:  # nothing to build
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
            plan=Plan((action,), (int(state.piece),)),  # one placement, valued with c and n
        )
