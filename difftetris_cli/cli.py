"""The ``difftetris`` command line: parse, build a config, call one library function.

Errors are one line on stderr (``Error: ...``) with exit code 2; results go to
stdout; progress bars go to stderr.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import typer

try:  # typer >= 0.20 vendors its own click
    from typer._click import exceptions as click_exc
except ImportError:  # pragma: no cover - older typer
    from click import exceptions as click_exc

from . import tetris as T
from .errors import UserError

app = typer.Typer(
    name="difftetris",
    help="Diffusion-MPC for Tetris: data, training, evaluation, and the paper's table.",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
    rich_markup_mode=None,
)

DB_HELP = "Run registry (SQLite). Created if missing."
DEFAULT_DB = "runs.db"


def _check_out_path(out: str) -> Path:
    p = Path(out)
    if p.is_dir():
        raise UserError(f"--out {p} is a directory; give a file path")
    if not p.parent.exists():
        raise UserError(f"--out {p}: folder {p.parent} does not exist (create it first)")
    return p


def _positive(name: str, value: int) -> None:
    if value <= 0:
        raise UserError(f"{name} must be a positive integer (got {value})")


def _choice(name: str, value: str, choices: tuple[str, ...]) -> None:
    if value not in choices:
        raise UserError(f"{name} must be one of {', '.join(choices)} (got {value!r})")


# ============================================================================ gen-data
@app.command("gen-data")
def gen_data(
    episodes: int = typer.Option(200, help="Teacher episodes to play."),
    max_steps: int = typer.Option(2000, help="Placement cap per teacher episode."),
    horizon: int = typer.Option(8, help="Window length H (actions per example)."),
    variant: str = typer.Option("loose", help="loose: top 20% episodes, every window; "
                                "strict: top 10%, only windows adding no hole."),
    top_pct: float = typer.Option(None, help="Override the variant's top percent of episodes."),
    board_health: bool = typer.Option(None, "--board-health/--no-board-health",
                                      help="Override the variant's hole filter."),
    expert_eval: str = typer.Option("eltetris", help="Expert board evaluation: heuristic "
                                    "(DESIGN §2) or eltetris."),
    death_penalty: float = typer.Option(T.DEFAULT_DEATH_PENALTY, help="Expert's death penalty."),
    out: str = typer.Option("data/teacher.npz", help="Output .npz path."),
    db: str = typer.Option(DEFAULT_DB, help=DB_HELP),
    seed: int = typer.Option(0, help="Run seed (episode i uses (seed, i))."),
    workers: int = typer.Option(1, help="Processes playing teacher episodes (0 = all cores)."),
) -> None:
    """Play expert episodes and save the best as H-step training windows."""
    from .dataset import GenDataConfig
    from .train import run_gen_data

    _positive("--episodes", episodes)
    _positive("--max-steps", max_steps)
    _positive("--horizon", horizon)
    _choice("--variant", variant, ("loose", "strict"))
    _choice("--expert-eval", expert_eval, ("heuristic", "eltetris"))
    if top_pct is not None and not 0 < top_pct <= 100:
        raise UserError(f"--top-pct must be in (0, 100] (got {top_pct})")
    if workers < 0:
        raise UserError("--workers must be >= 0")
    if Path(out).parent != Path("data"):  # the default folder is created once --db is checked
        _check_out_path(out)
    cfg = GenDataConfig(episodes=episodes, max_steps=max_steps, horizon=horizon, variant=variant,
                        top_pct=top_pct, board_health=board_health, seed=seed,
                        expert_eval=expert_eval, death_penalty=death_penalty, workers=workers,
                        out=out)
    summary = run_gen_data(cfg, db)
    typer.echo(json.dumps(summary))


# ============================================================================ train-denoiser
@app.command("train-denoiser")
def train_denoiser(
    data: str = typer.Option("data/teacher.npz", help="Dataset from gen-data."),
    out: str = typer.Option("data/denoiser.safetensors", help="Checkpoint path."),
    epochs: int = typer.Option(10, help="Training epochs."),
    batch_size: int = typer.Option(256, help="Batch size."),
    lr: float = typer.Option(3e-4, help="AdamW learning rate."),
    weight_decay: float = typer.Option(0.01, help="AdamW weight decay."),
    grad_clip: float = typer.Option(1.0, help="Gradient-norm clip."),
    val_frac: float = typer.Option(0.05, help="Held-out fraction (split by episode)."),
    horizon: int = typer.Option(None, help="Model horizon (default: the dataset's)."),
    d_model: int = typer.Option(128, help="Transformer width d."),
    layers: int = typer.Option(4, help="Transformer layers."),
    heads: int = typer.Option(4, help="Attention heads."),
    ff: int = typer.Option(512, help="Feed-forward width."),
    dropout: float = typer.Option(0.1, help="Dropout."),
    seed: int = typer.Option(0, help="Seed (initialisation, split, masking, batches)."),
    threads: int = typer.Option(0, help="Torch threads (0 = all cores)."),
    max_minutes: float = typer.Option(None, help="Stop after this many minutes (whole epochs)."),
    init: str = typer.Option(None, help="Start from this denoiser checkpoint's weights "
                             "(same architecture) instead of a fresh initialisation."),
    db: str = typer.Option(DEFAULT_DB, help=DB_HELP),
) -> None:
    """Train the PlanDenoiser with the MaskGIT objective (DESIGN §4)."""
    from .train import DenoiserTrainConfig, run_train_denoiser

    _positive("--epochs", epochs)
    _positive("--batch-size", batch_size)
    if not lr > 0:
        raise UserError("--lr must be > 0")
    if not 0 <= val_frac < 1:
        raise UserError("--val-frac must be in [0, 1)")
    _check_out_path(out)
    cfg = DenoiserTrainConfig(data=data, out=out, epochs=epochs, batch_size=batch_size, lr=lr,
                              weight_decay=weight_decay, grad_clip=grad_clip, val_frac=val_frac,
                              horizon=horizon, d_model=d_model, n_layers=layers, n_heads=heads,
                              d_ff=ff, dropout=dropout, seed=seed, threads=threads,
                              max_minutes=max_minutes, init=init)
    typer.echo(json.dumps(run_train_denoiser(cfg, db)))


# ============================================================================ eval
@app.command("eval")
def eval_cmd(
    planner: str = typer.Option("diffusion", help="diffusion (the paper's), expert, or dqn "
                                "(the critic as a greedy policy)."),
    episodes: int = typer.Option(5, help="Episodes to play."),
    seed: int = typer.Option(0, help="Run seed: episode i sees the pieces of (seed, i)."),
    max_steps: int = typer.Option(2000, help="Placement cap per episode."),
    K: int = typer.Option(64, "--K", help="Candidates per decision."),
    H: int = typer.Option(4, "--H", help="Planning horizon (<= the denoiser's)."),
    S: int = typer.Option(8, "--S", help="MaskGIT decoding steps (--constraint none)."),
    tau: float = typer.Option(1.0, help="Sampling temperature."),
    constraint: str = typer.Option("mask", help="mask: feasibility-masked autoregressive "
                                   "sampling; none: MaskGIT parallel decoding."),
    rerank: str = typer.Option("heuristic", help="heuristic, dqn, or hybrid."),
    alpha: float = typer.Option(0.05, help="Hybrid weight of the z-scored critic."),
    death_penalty: float = typer.Option(T.DEFAULT_DEATH_PENALTY,
                                        help="Rollout score cost of an imagined death."),
    oracle_pieces: bool = typer.Option(False, "--oracle-pieces",
                                       help="Ablation: imagine the true future pieces."),
    expert_eval: str = typer.Option("eltetris", help="Board evaluation of --planner expert."),
    denoiser: str = typer.Option(None, help="Denoiser checkpoint (default: the shipped one)."),
    dqn: str = typer.Option(None, help="Critic checkpoint (default: the shipped one)."),
    precision: str = typer.Option("fp32", help="Denoiser arithmetic: fp32 (the reference) "
                                  "or bf16 (faster where the CPU has bf16 units; changes play)."),
    compile: bool = typer.Option(False, "--compile/--no-compile",
                                 help="torch.compile the denoiser (changes float results)."),
    label: str = typer.Option(None, help="Label of the run (the report's Configuration)."),
    workers: int = typer.Option(1, help="Episode processes (0 = all cores)."),
    threads: int = typer.Option(1, help="Torch threads per process."),
    resume: str = typer.Option(None, help="Continue an unfinished run by id (its options are "
                               "taken from the registry)."),
    db: str = typer.Option(DEFAULT_DB, help=DB_HELP),
) -> None:
    """Play episodes with a planner and record every decision in the registry."""
    from .evaluate import evaluate
    from .runner import EvalConfig

    cfg = EvalConfig(planner=planner, episodes=episodes, seed=seed, max_steps=max_steps, K=K,
                     H=H, S=S, tau=tau, constraint=constraint, rerank=rerank, alpha=alpha,
                     death_penalty=death_penalty, oracle_pieces=oracle_pieces,
                     expert_eval=expert_eval, denoiser=denoiser, dqn=dqn,
                     precision=precision, compile=compile, label=label,
                     workers=workers, threads=threads)
    summary = evaluate(cfg, db, resume=resume)
    typer.echo(json.dumps(summary))


def _register_optional_commands() -> None:
    """Commands living in their own modules (each adds itself to ``app``)."""
    import importlib

    for name in ("cli_dqn", "cli_report", "cli_bench"):
        try:
            importlib.import_module(f"{__package__}.{name}")
        except ModuleNotFoundError as exc:
            if exc.name != f"{__package__}.{name}":
                raise


_register_optional_commands()


def main(argv: list[str] | None = None) -> None:
    """Console entry point: one-line errors, exit code 2."""
    try:
        rc = app(args=argv, standalone_mode=False, prog_name="difftetris")
        if rc == 130:  # typer turns Ctrl-C into Exit(130) and returns it
            raise KeyboardInterrupt
        if isinstance(rc, int) and rc:
            sys.exit(rc)
    except UserError as exc:
        print(f"Error: {exc}", file=sys.stderr)
        sys.exit(2)
    except click_exc.NoArgsIsHelpError as exc:
        exc.show()
        sys.exit(0)
    except click_exc.UsageError as exc:
        print(f"Error: {exc.format_message()}", file=sys.stderr)
        sys.exit(2)
    except typer.Abort:
        print("Error: aborted", file=sys.stderr)
        sys.exit(130)
    except KeyboardInterrupt:
        print("Error: interrupted (the run is marked 'interrupted' in the registry)",
              file=sys.stderr)
        sys.exit(130)
    except typer.Exit as exc:
        sys.exit(exc.exit_code)

