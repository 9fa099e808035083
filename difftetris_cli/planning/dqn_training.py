"""Double DQN for the critic (DESIGN §6), in the spirit of CleanRL's ``dqn.py``.

``DQNTrainConfig`` holds every hyperparameter with its default; ``train_dqn`` is the
whole loop, read top to bottom: the batched training game (``game.training``), a numpy
replay ring buffer, epsilon-greedy over *feasible* actions, a target network,
double-DQN targets whose max runs over the next state's feasible actions only, Huber
loss, Adam, gradient clipping. The network and its checkpoints are ``critic``.
"""

from __future__ import annotations

import copy
import math
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from ..errors import OptionError, check_choice, check_float, check_int
from ..game import engine as T
from ..game import seeds
from ..game.training import TrainGames
from .critic import (
    DEFAULT_CRITIC_REWARD,
    HEADS,
    DQNConfig,
    QNetwork,
    masked_argmax,
    rows_to_boards,
    save_dqn,
)
from .device import DEFAULT_DEVICE, DEVICES, resolve_device

MAX_COUNT = 2**31 - 1
"""Cap of the count options (steps, buffer sizes): far above any run, inside int32."""
MAX_WIDTH = 4096
"""Cap of a layer width option."""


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
    reward: str = DEFAULT_CRITIC_REWARD
    max_steps: int = 500
    seed: int = 0
    threads: int = 1
    device: str = DEFAULT_DEVICE
    """Where the networks and the sampled batches live (``planning.device.DEVICES``); the
    games and the replay buffer stay numpy. Only cpu is bit-reproducible."""
    metrics_interval: int = 10_000
    model: DQNConfig = field(default_factory=DQNConfig)
    out: str | None = None
    demos: str | None = None
    """A teacher dataset (``gen-data``) whose steps are replayed beside the
    critic's own transitions (``game.training.demo_transitions``); None: none."""
    demo_fraction: float = 0.25
    """With ``demos``: the share of every batch drawn from them."""

    def to_dict(self) -> dict[str, Any]:
        """Every option; the demo options only when ``demos`` is set, so a run without them
        stores (and hashes) the options it did before they existed."""
        d = asdict(self)
        d["model"] = self.model.to_dict()
        if self.demos is None:
            del d["demos"], d["demo_fraction"]
        return d

    def validate(self) -> None:
        """One ``OptionError`` per bad option, naming its field (no file is touched)."""
        for name in ("steps", "num_envs", "replay_size", "batch_size", "train_frequency",
                     "target_sync", "max_steps", "threads", "metrics_interval"):
            check_int(name, getattr(self, name), 1, MAX_COUNT)
        check_int("learning_starts", self.learning_starts, 0, MAX_COUNT)
        check_int("seed", self.seed, 0)
        if self.batch_size > self.replay_size:
            raise OptionError("batch_size", f"{self.batch_size} exceeds replay_size "
                                            f"{self.replay_size}")
        check_float("gamma", self.gamma, 0.0, 1.0, hi_open=True)
        for name in ("lr", "lr_final", "huber_delta", "grad_clip"):
            check_float(name, getattr(self, name), 0.0, lo_open=True)
        for name in ("eps_start", "eps_end"):
            check_float(name, getattr(self, name), 0.0, 1.0)
        check_float("eps_fraction", self.eps_fraction, 0.0, 1.0, lo_open=True)
        check_float("demo_fraction", self.demo_fraction, 0.0, 1.0)
        if self.demos is None and self.demo_fraction != DQNTrainConfig.demo_fraction:
            raise OptionError("demo_fraction", "needs --demos (a teacher dataset)")
        check_choice("reward", self.reward, T.REWARDS)
        check_choice("device", self.device, DEVICES)
        check_choice("head", self.model.head, HEADS)
        if not self.model.conv_channels or min(self.model.conv_channels) <= 0:
            raise OptionError("conv_channels", "must be positive integers, e.g. 32,32")
        for name in ("col_channels", "piece_emb", "hidden"):
            check_int(name, getattr(self.model, name), 1, MAX_WIDTH)
        check_int("row_channels", self.model.row_channels, 0, MAX_WIDTH)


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


def _batch_tensors(batch: dict[str, np.ndarray],
                   device: torch.device | None = None) -> dict[str, torch.Tensor]:
    """A replay sample as tensors on ``device`` (None: the CPU)."""
    out = {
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
    return out if device is None else {k: v.to(device) for k, v in out.items()}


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


def demo_buffer(transitions: dict[str, np.ndarray]) -> ReplayBuffer:
    """A replay buffer holding exactly ``transitions`` (``game.training.demo_transitions``)."""
    buffer = ReplayBuffer(max(1, len(transitions["action"])))
    buffer.add(**transitions)
    return buffer


def sample_batch(buffer: ReplayBuffer, demos: ReplayBuffer | None, batch_size: int,
                 demo_fraction: float, rng: np.random.Generator) -> dict[str, np.ndarray]:
    """``batch_size`` transitions: ``round(batch_size * demo_fraction)`` from ``demos``
    (when given and not empty), the rest from the critic's own ``buffer``."""
    if demos is None or len(demos) == 0:
        return buffer.sample(batch_size, rng)
    n_demo = int(round(batch_size * demo_fraction))
    own, demo = buffer.sample(batch_size - n_demo, rng), demos.sample(n_demo, rng)
    return {k: np.concatenate([own[k], demo[k]]) for k in own}


def train_dqn(cfg: DQNTrainConfig, registry=None, run_id: str | None = None,
              progress: ProgressFn | None = None,
              demos: dict[str, np.ndarray] | None = None) -> dict[str, Any]:
    """Train a critic by (double) DQN; save it to ``cfg.out`` if set; return metrics.

    ``registry.add_metrics(run_id, transitions, {...})`` receives, every
    ``metrics_interval`` transitions: ``loss``, ``q_mean`` (mean Q(s, a) of the trained
    batches), ``episode_score`` and ``episode_length`` (means over the training games
    that ended in the interval, when any did), ``episodes``, ``epsilon`` and ``lr``.
    ``progress(transitions_done, info)`` is called every few hundred transitions.
    ``demos`` (the transitions of ``cfg.demos``, loaded by the caller) fill a second,
    fixed buffer from which ``cfg.demo_fraction`` of every batch is drawn: the critic
    learns from the teacher's states and actions as well as from its own play.

    Deterministic for a seed on CPU: torch and numpy are seeded from ``cfg.seed``,
    the games' pieces come from ``engine.episode_rng`` and one thread is the default.
    On ``cfg.device`` cuda or mps the networks start from the same (CPU-initialised)
    weights and see the same first batches, but their float results, hence training,
    drift from the CPU's (docs/device.md).
    The returned dict holds the last interval's metrics, ``transitions``, ``updates``,
    ``episodes``, the mean score/length of the last 100 training games and ``seconds``.
    """
    cfg.validate()
    device = resolve_device(cfg.device)
    torch.set_num_threads(cfg.threads)
    torch.manual_seed(cfg.seed)
    rng = np.random.default_rng([cfg.seed, seeds.DQN_TRAINING])
    t0 = time.perf_counter()

    online = QNetwork(cfg.model).to(device)  # initialised on the CPU, then moved
    target = copy.deepcopy(online)
    target.eval()
    optimizer = torch.optim.Adam(online.parameters(), lr=cfg.lr)
    buffer = ReplayBuffer(cfg.replay_size)
    demo = demo_buffer(demos) if demos is not None else None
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
            q = online(rows_to_boards(games.rows).to(device),
                       torch.from_numpy(games.piece).to(device),
                       torch.from_numpy(games.next_piece).to(device)).cpu().numpy()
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
                batch = _batch_tensors(sample_batch(buffer, demo, cfg.batch_size,
                                                    cfg.demo_fraction, rng), device)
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
    """The options stored in the checkpoint. The output path is left out (same run, same
    bytes wherever it is written), and so is the device: a CPU run writes the very bytes
    it wrote before the option existed (the shipped file's sha256); the run's config in
    the registry and the sidecar record the device. ``save_checkpoint`` stores ``demos``
    relative to the working directory (the Makefile's form) or as its sha256
    (``checkpoints.reproducible_train``)."""
    d = cfg.to_dict()
    d.pop("out", None)
    d.pop("device", None)
    return d


