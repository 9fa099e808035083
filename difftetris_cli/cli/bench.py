"""``difftetris bench``: the planner's speed (defaults: ``benchmarking.bench.BenchConfig``).

A thin wrapper: build a ``BenchConfig``, validate it, call ``run_bench`` (or ``run_grid``),
print a Rich table or JSON. Progress and notes go to stderr.
"""

from __future__ import annotations

import typer

from ..benchmarking.bench import BenchConfig
from ..planning.architectures import ALL_RERANKS
from ..planning.base import CONSTRAINTS
from ..planning.causal.spec import TAILS
from ..planning.maskgit.spec import PRECISIONS, RERANKS
from .app import DEVICE_HELP, app

_B = BenchConfig()


@app.command("bench")
def bench_cmd(
    K: int = typer.Option(_B.K, "--K", help="Candidates per decision."),
    H: int = typer.Option(_B.H, "--H", help="Planning horizon (<= the denoiser's)."),
    S: int = typer.Option(_B.S, "--S", help="maskgit (v1) only: MaskGIT decoding steps "
                   "(--constraint none)."),
    constraint: str = typer.Option(_B.constraint, help=f"{', '.join(CONSTRAINTS)}: "
                                   "feasibility-masked autoregressive sampling, or unmasked "
                                   "decoding."),
    rerank: str = typer.Option(_B.rerank, help=f"{', '.join(ALL_RERANKS)} (v1: "
                               f"{', '.join(RERANKS)})."),
    futures: int = typer.Option(_B.futures, help="causal (v2) only: imagined futures per "
                                "candidate."),
    gamma: float = typer.Option(_B.gamma, help="causal (v2) only, --rerank mpc: discount."),
    tail: str = typer.Option(_B.tail, help=f"causal (v2) only: {', '.join(TAILS)} "
                             "(see eval --help)."),
    baseline: str = typer.Option(_B.baseline, help="Also time this denoiser (a name such as "
                                 "v1, or a path) on the same states in the same process, "
                                 "and report speedup_vs_baseline."),
    alpha: float = typer.Option(_B.alpha, help="Hybrid weight of the z-scored critic."),
    decisions: int = typer.Option(_B.decisions, help="Bench states (decisions timed per method)."),
    sequential_decisions: int = typer.Option(
        _B.sequential_decisions, help="Decisions of the one-candidate-at-a-time reference "
        "(10-50x slower per decision)."),
    sequential: bool = typer.Option(_B.sequential, "--sequential/--no-sequential",
                                    help="Time the sequential reference (speedup)."),
    threads: int = typer.Option(_B.threads, help="Torch threads (torch.set_num_threads)."),
    device: str = typer.Option(_B.device, help=DEVICE_HELP),
    seed: int = typer.Option(_B.seed, help="Seed of the bench states and the planner's draws."),
    denoiser: str = typer.Option(_B.denoiser, help="Denoiser checkpoint: a shipped name "
                                 "(v1, v2) or a path (default: v1, the paper's, whose grid "
                                 "the docs track)."),
    dqn: str = typer.Option(_B.dqn, help="Critic checkpoint for --rerank dqn/hybrid (default: "
                            "the shipped one)."),
    value: str = typer.Option(_B.value, help="Value model for --rerank value (default: the "
                              "shipped one)."),
    tetris_weights: str = typer.Option(_B.tetris_weights, help="--rerank score only: "
                                       "another tetris evaluation, a shipped name (surface, "
                                       "surface-tall, band, fitted, fitted-fast) or a weights "
                                       "file (eval --help)."),
    precision: str = typer.Option(_B.precision, help=f"The plan model's "
                                  f"denoiser arithmetic ({', '.join(PRECISIONS)}): fp32 "
                                  "(the reference, "
                                  "decisions unchanged) or bf16 (faster on bf16 CPUs; changes "
                                  "float results, see fp32_agreement)."),
    compile: bool = typer.Option(_B.compile, "--compile/--no-compile",
                                 help="torch.compile the denoiser's passes (maskgit) or "
                                 "its one-token decode steps (causal) (inductor; seconds "
                                 "with a warm "
                                 "compile cache, minutes the first time, before timing "
                                 "starts; changes float results)."),
    grid: bool = typer.Option(False, "--grid", help="The paper's grid: K 16/32/64 x H 8/4 "
                              "(overrides --K and --H)."),
    json_out: bool = typer.Option(False, "--json", help="JSON instead of a table: one line per "
                                  "configuration (with --grid, one list), last on stdout."),
) -> None:
    """Time one planning step: batched (what eval runs) vs one candidate at a time vs
    the bare forward passes, with a breakdown of where the batched time goes."""
    from ..benchmarking.bench import dumps, render_table, run_bench, run_grid

    cfg = BenchConfig(K=K, H=H, S=S, constraint=constraint, rerank=rerank, alpha=alpha,
                      decisions=decisions, sequential_decisions=sequential_decisions,
                      sequential=sequential, threads=threads, seed=seed, denoiser=denoiser,
                      dqn=dqn, value=value, precision=precision, compile=compile, baseline=baseline,
                      futures=futures, gamma=gamma, tail=tail, device=device,
                      tetris_weights=tetris_weights)
    cfg.validate()
    results = run_grid(cfg) if grid else [run_bench(cfg)]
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
