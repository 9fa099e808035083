"""``difftetris train-dqn``: parse, build a ``DQNTrainConfig``, call ``dqn.train_dqn``.

The run is registered (``runs``, ``metrics``, ``artifacts`` with ``kind='dqn'``); the
checkpoint gets a JSON sidecar (same stem, ``.json``) with the options, the run id and
the final metrics. Every default below is ``DQNTrainConfig``'s, so that
``difftetris train-dqn --out difftetris_cli/weights/dqn.safetensors`` (``make dqn``)
reproduces the shipped weights.
"""

from __future__ import annotations

import json

import typer

from ..planning.critic import HEADS, DQNConfig
from ..planning.dqn_training import DQNTrainConfig
from .app import DB_HELP, DEFAULT_DB, DEVICE_HELP, _check_out_path, app, positive_ints

DQN_OUT = "data/dqn.safetensors"
_D = DQNTrainConfig()
_M = _D.model


@app.command("train-dqn")
def train_dqn_cmd(
    steps: int = typer.Option(_D.steps, help="Environment transitions (placements, all "
                              "parallel games together) to train for."),
    out: str = typer.Option(DQN_OUT, help="Checkpoint path (safetensors); a "
                            "JSON sidecar with the same stem is written beside it."),
    db: str = typer.Option(DEFAULT_DB, help=DB_HELP),
    seed: int = typer.Option(_D.seed, help="Seed of the weights, exploration, replay "
                             "sampling and training games."),
    reward: str = typer.Option(_D.reward, help="env: DESIGN §1 (points + 0.2 per "
                               "placement, -10 on game over); shaped: DESIGN §6 (line "
                               "bonus - 2 d(holes) - 0.05 d(height) - 0.02 d(bump), -10 "
                               "at top-out); points: env plus shaped's board terms (the "
                               "game's points, shaped)."),
    num_envs: int = typer.Option(_D.num_envs, help="Training games played side by side."),
    replay_size: int = typer.Option(_D.replay_size, help="Replay buffer capacity "
                                    "(transitions)."),
    batch_size: int = typer.Option(_D.batch_size, help="Transitions per gradient step."),
    gamma: float = typer.Option(_D.gamma, help="Discount factor."),
    lr: float = typer.Option(_D.lr, help="Adam learning rate at the start."),
    lr_final: float = typer.Option(_D.lr_final, help="Learning rate at the end (linear "
                                   "decay over training)."),
    eps_start: float = typer.Option(_D.eps_start, help="Initial exploration rate."),
    eps_end: float = typer.Option(_D.eps_end, help="Final exploration rate."),
    eps_fraction: float = typer.Option(_D.eps_fraction, help="Fraction of --steps over "
                                       "which epsilon decays linearly."),
    learning_starts: int = typer.Option(_D.learning_starts, help="Transitions collected "
                                        "before the first gradient step."),
    train_frequency: int = typer.Option(_D.train_frequency, help="One gradient step per "
                                        "this many transitions."),
    target_sync: int = typer.Option(_D.target_sync, help="Copy the online network into "
                                    "the target network every this many gradient steps."),
    double_dqn: bool = typer.Option(_D.double_dqn, "--double-dqn/--no-double-dqn",
                                    help="Double DQN: the online network picks the "
                                    "bootstrap action, the target network values it."),
    huber_delta: float = typer.Option(_D.huber_delta, help="Huber loss threshold."),
    grad_clip: float = typer.Option(_D.grad_clip, help="Gradient-norm clip."),
    max_steps: int = typer.Option(_D.max_steps, help="Placement cap of a training game "
                                  "(truncated, still bootstrapped)."),
    threads: int = typer.Option(_D.threads, help="Torch threads."),
    device: str = typer.Option(_D.device, help=DEVICE_HELP),
    metrics_interval: int = typer.Option(_D.metrics_interval, help="Write metrics every "
                                         "this many transitions."),
    conv_channels: str = typer.Option(",".join(str(c) for c in _M.conv_channels),
                                      help="Channels of the 3x3 convolutions, comma-separated."),
    row_channels: int = typer.Option(_M.row_channels, help="Row-summary channels (0 = none)."),
    col_channels: int = typer.Option(_M.col_channels, help="Features per column."),
    piece_emb: int = typer.Option(_M.piece_emb, help="Piece embedding size (c and n)."),
    hidden: int = typer.Option(_M.hidden, help="Hidden width of the value / dense MLP."),
    head: str = typer.Option(_M.head, help=f"Q head: {' or '.join(HEADS)}."),
    demos: str | None = typer.Option(_D.demos, help="A teacher dataset (gen-data) "
                                     "whose steps are replayed beside the critic's own "
                                     "transitions; its sha256 is recorded."),
    demo_fraction: float = typer.Option(_D.demo_fraction, help="With --demos: the share of "
                                        "every batch drawn from them."),
) -> None:
    """Train the DQN critic (double DQN, replay, target network; DESIGN §6)."""
    from ..runs.jobs import run_train_dqn


    channels = positive_ints("--conv-channels", conv_channels, "32,32")
    model = DQNConfig(conv_channels=channels, row_channels=row_channels,
                      col_channels=col_channels, piece_emb=piece_emb, hidden=hidden, head=head)
    cfg = DQNTrainConfig(
        steps=steps, num_envs=num_envs, replay_size=replay_size, batch_size=batch_size,
        gamma=gamma, lr=lr, lr_final=lr_final, eps_start=eps_start, eps_end=eps_end,
        eps_fraction=eps_fraction, learning_starts=learning_starts,
        train_frequency=train_frequency, target_sync=target_sync, double_dqn=double_dqn,
        huber_delta=huber_delta, grad_clip=grad_clip, reward=reward, max_steps=max_steps,
        seed=seed, threads=threads, device=device, metrics_interval=metrics_interval,
        model=model, out=out, demos=demos, demo_fraction=demo_fraction)
    _check_out_path(out)
    typer.echo(json.dumps(run_train_dqn(cfg, db)))
