"""``difftetris eval``: play episodes with a planner, record every decision."""

from __future__ import annotations

import json

import typer

from ..game import engine as T
from .app import DB_HELP, DEFAULT_DB, app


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
    from ..experiments.evaluate import evaluate
    from ..experiments.runner import EvalConfig

    cfg = EvalConfig(planner=planner, episodes=episodes, seed=seed, max_steps=max_steps, K=K,
                     H=H, S=S, tau=tau, constraint=constraint, rerank=rerank, alpha=alpha,
                     death_penalty=death_penalty, oracle_pieces=oracle_pieces,
                     expert_eval=expert_eval, denoiser=denoiser, dqn=dqn,
                     precision=precision, compile=compile, label=label,
                     workers=workers, threads=threads)
    summary = evaluate(cfg, db, resume=resume)
    typer.echo(json.dumps(summary))
