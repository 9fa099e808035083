"""``difftetris bench``: the planner's speed (``cli.py`` imports this module).

A thin wrapper: check the options, build a ``BenchConfig``, call ``bench.run_bench``
(or ``run_grid``), print a Rich table or JSON. Progress and notes go to stderr.
"""

from __future__ import annotations

import typer

from ..errors import UserError
from ..game import engine as T
from .app import _choice, _positive, app


@app.command("bench")
def bench_cmd(
    K: int = typer.Option(64, "--K", help="Candidates per decision."),
    H: int = typer.Option(8, "--H", help="Planning horizon (<= the denoiser's)."),
    S: int = typer.Option(8, "--S", help="MaskGIT decoding steps (--constraint none)."),
    constraint: str = typer.Option("mask", help="mask: feasibility-masked autoregressive "
                                   "sampling; none: MaskGIT parallel decoding."),
    rerank: str = typer.Option("heuristic", help="heuristic, dqn, or hybrid."),
    alpha: float = typer.Option(0.05, help="Hybrid weight of the z-scored critic."),
    decisions: int = typer.Option(50, help="Bench states (decisions timed per method)."),
    sequential_decisions: int = typer.Option(
        5, help="Decisions of the one-candidate-at-a-time reference (10-50x slower per decision)."),
    sequential: bool = typer.Option(True, "--sequential/--no-sequential",
                                    help="Time the sequential reference (speedup)."),
    threads: int = typer.Option(1, help="Torch threads (torch.set_num_threads)."),
    seed: int = typer.Option(0, help="Seed of the bench states and the planner's draws."),
    denoiser: str = typer.Option(None, help="Denoiser checkpoint (default: the shipped one, "
                                 "else a randomly initialised model, with a note)."),
    dqn: str = typer.Option(None, help="Critic checkpoint for --rerank dqn/hybrid (default: "
                            "the shipped one, else a randomly initialised critic)."),
    precision: str = typer.Option("fp32", help="Denoiser arithmetic: fp32 (the reference, "
                                  "decisions unchanged) or bf16 (faster on bf16 CPUs; changes "
                                  "float results, see fp32_agreement)."),
    compile: bool = typer.Option(False, "--compile/--no-compile",
                                 help="torch.compile the denoiser (inductor; seconds with a warm "
                                 "compile cache, minutes the first time, before timing "
                                 "starts; changes float results)."),
    grid: bool = typer.Option(False, "--grid", help="The paper's grid: K 16/32/64 x H 8/4 "
                              "(overrides --K and --H)."),
    json_out: bool = typer.Option(False, "--json", help="JSON instead of a table: one line per "
                                  "configuration (with --grid, one list), last on stdout."),
) -> None:
    """Time one planning step: batched (what eval runs) vs one candidate at a time vs
    the bare forward passes, with a breakdown of where the batched time goes."""
    from ..experiments.bench import (
        BENCH_PRECISIONS,
        CONSTRAINTS,
        RERANKS,
        BenchConfig,
        BenchSkip,
        dumps,
        render_table,
        run_bench,
        run_grid,
        skipped_record,
    )

    _positive("--K", K)
    _positive("--H", H)
    _positive("--S", S)
    _positive("--decisions", decisions)
    _positive("--threads", threads)
    if sequential_decisions < 0:
        raise UserError(f"--sequential-decisions must be >= 0 (got {sequential_decisions})")
    if not alpha >= 0:
        raise UserError(f"--alpha must be >= 0 (got {alpha})")
    _choice("--constraint", constraint, CONSTRAINTS)
    _choice("--rerank", rerank, RERANKS)
    _choice("--precision", precision, BENCH_PRECISIONS)
    cfg = BenchConfig(K=K, H=H, S=S, constraint=constraint, rerank=rerank, alpha=alpha,
                      death_penalty=T.DEFAULT_DEATH_PENALTY, decisions=decisions,
                      sequential_decisions=sequential_decisions, sequential=sequential,
                      threads=threads, seed=seed, denoiser=denoiser, dqn=dqn,
                      precision=precision, compile=compile)
    try:
        results = run_grid(cfg) if grid else [run_bench(cfg)]
    except BenchSkip as exc:
        typer.echo(f"note: skipping {constraint}/{rerank}: {exc}", err=True)
        results = [skipped_record(cfg, str(exc))]
    if json_out:
        if grid:
            typer.echo(dumps(results))
        else:
            for r in results:
                typer.echo(dumps(r))
        return
    from rich.console import Console

    console = Console()
    if not console.is_terminal:  # piped: do not squeeze the table into 80 columns
        console = Console(width=160)
    console.print(render_table(results))
