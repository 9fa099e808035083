"""``difftetris train-dqn``: parse, build a ``DQNTrainConfig``, call ``dqn.train_dqn``.

The run is registered (``runs``, ``metrics``, ``artifacts`` with ``kind='dqn'``); the
checkpoint gets a JSON sidecar (same stem, ``.json``) with the options, the run id and
the final metrics. Every default below is ``DQNTrainConfig``'s, so that
``difftetris train-dqn --out difftetris_cli/weights/dqn.safetensors`` (``make dqn``)
reproduces the shipped weights.
"""

from __future__ import annotations

import json
import signal
from pathlib import Path

import typer

from ..errors import UserError
from ..planning.critic import HEADS, REWARDS, DQNConfig, DQNTrainConfig
from .app import DB_HELP, DEFAULT_DB, _check_out_path, app

_D = DQNTrainConfig()
_M = _D.model


def _parse_channels(text: str) -> tuple[int, ...]:
    try:
        values = tuple(int(v) for v in text.split(",") if v.strip())
    except ValueError:
        raise UserError(f"--conv-channels must be comma-separated integers, e.g. 32,32 "
                        f"(got {text!r})") from None
    if not values or min(values) <= 0:
        raise UserError(f"--conv-channels must be positive integers, e.g. 32,32 (got {text!r})")
    return values


class _Terminated(BaseException):
    """SIGTERM, raised in the main thread so the run is marked interrupted."""


def _raise_terminated(signum, frame):  # pragma: no cover - signal handler
    raise _Terminated()


@app.command("train-dqn")
def train_dqn_cmd(
    steps: int = typer.Option(_D.steps, help="Environment transitions (placements, all "
                              "parallel games together) to train for."),
    out: str = typer.Option("data/dqn.safetensors", help="Checkpoint path (safetensors); a "
                            "JSON sidecar with the same stem is written beside it."),
    db: str = typer.Option(DEFAULT_DB, help=DB_HELP),
    seed: int = typer.Option(_D.seed, help="Seed of the weights, exploration, replay "
                             "sampling and training games."),
    reward: str = typer.Option(_D.reward, help="env: DESIGN §1 (points + 0.2 per "
                               "placement, -10 on game over); shaped: DESIGN §6 (line "
                               "bonus - 2 d(holes) - 0.05 d(height) - 0.02 d(bump), -10 "
                               "at top-out)."),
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
    metrics_interval: int = typer.Option(_D.metrics_interval, help="Write metrics every "
                                         "this many transitions."),
    conv_channels: str = typer.Option(",".join(str(c) for c in _M.conv_channels),
                                      help="Channels of the 3x3 convolutions, comma-separated."),
    row_channels: int = typer.Option(_M.row_channels, help="Row-summary channels (0 = none)."),
    col_channels: int = typer.Option(_M.col_channels, help="Features per column."),
    piece_emb: int = typer.Option(_M.piece_emb, help="Piece embedding size (c and n)."),
    hidden: int = typer.Option(_M.hidden, help="Hidden width of the value / dense MLP."),
    head: str = typer.Option(_M.head, help=f"Q head: {' or '.join(HEADS)}."),
) -> None:
    """Train the DQN critic (double DQN, replay, target network; DESIGN §6)."""
    from ..experiments.progress import make_progress
    from ..experiments.registry import Registry, check_db_path
    from ..planning.critic import train_dqn

    if reward not in REWARDS:
        raise UserError(f"--reward must be one of {', '.join(REWARDS)} (got {reward!r})")
    model = DQNConfig(conv_channels=_parse_channels(conv_channels), row_channels=row_channels,
                      col_channels=col_channels, piece_emb=piece_emb, hidden=hidden, head=head)
    cfg = DQNTrainConfig(
        steps=steps, num_envs=num_envs, replay_size=replay_size, batch_size=batch_size,
        gamma=gamma, lr=lr, lr_final=lr_final, eps_start=eps_start, eps_end=eps_end,
        eps_fraction=eps_fraction, learning_starts=learning_starts,
        train_frequency=train_frequency, target_sync=target_sync, double_dqn=double_dqn,
        huber_delta=huber_delta, grad_clip=grad_clip, reward=reward, max_steps=max_steps,
        seed=seed, threads=threads, metrics_interval=metrics_interval, model=model, out=out)
    cfg.validate()
    out_path = _check_out_path(out)
    sidecar = out_path.with_suffix(".json")
    if sidecar.is_dir():
        raise UserError(f"sidecar {sidecar} is a directory; choose another --out")
    check_db_path(db)

    registry = Registry(db)
    run_id = registry.start_run("train-dqn", cfg.to_dict(), label="dqn")
    previous = signal.signal(signal.SIGTERM, _raise_terminated)
    try:
        with make_progress() as progress:
            task = progress.add_task("train-dqn", total=cfg.steps, info="")

            def tick(done: int, info: str) -> None:
                progress.update(task, completed=done, info=info)

            metrics = train_dqn(cfg, registry, run_id, tick)
        meta = {"run_id": run_id, "config": cfg.model.to_dict(), "metrics": metrics}
        digest = registry.add_artifact(out_path, "dqn", run_id, meta)
        sidecar.write_text(json.dumps({"kind": "dqn", "run_id": run_id, "sha256": digest,
                                       "checkpoint": Path(out).name, "config": cfg.to_dict(),
                                       "metrics": metrics}, indent=2, sort_keys=True) + "\n")
    except (KeyboardInterrupt, _Terminated):
        registry.set_status(run_id, "interrupted")
        raise KeyboardInterrupt from None
    except BaseException as exc:
        registry.set_status(run_id, "failed", error=f"{type(exc).__name__}: {exc}")
        raise
    finally:
        signal.signal(signal.SIGTERM, previous)
    registry.set_status(run_id, "complete")
    summary = {"run_id": run_id, "out": out, "sidecar": str(sidecar), "sha256": digest,
               "transitions": metrics["transitions"], "updates": metrics["updates"],
               "episodes": metrics["episodes"], "recent_score": metrics["recent_score"],
               "recent_length": metrics["recent_length"], "seconds": metrics["seconds"]}
    typer.echo(json.dumps(summary))
