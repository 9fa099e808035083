"""``difftetris eval``: play episodes with a planner, record every decision.

Every default and choice list is read from where it is defined: ``EvalConfig`` (the
defaults), ``evaluation.config.PLANNERS`` and ``BACKENDS``, ``planning.base`` (constraints),
the architectures' records (``planning.maskgit.arch``, ``planning.causal.arch``: reranks,
precisions, tails), ``game.expert`` (expert evaluations).
"""

from __future__ import annotations

import json
import shlex
import sys
from typing import Any

import typer

from ..evaluation.config import BACKENDS, PLANNERS, EvalConfig
from ..game.expert import EXPERT_EVALS
from ..planning.architectures import ALL_RERANKS
from ..planning.base import CONSTRAINTS
from ..planning.causal.spec import TAILS
from ..planning.maskgit.spec import PRECISIONS, RERANKS
from .app import DB_HELP, DEFAULT_DB, DEVICE_HELP, _choice, app

_E = EvalConfig()

OUTPUT_FORMATS = ("text", "json")
"""``--format`` choices; without it, text on a terminal and JSON anywhere else."""


def _one_of(choices) -> str:
    return ", ".join(choices)


@app.command("eval")
def eval_cmd(
    planner: str = typer.Option(_E.planner, help=f"{_one_of(PLANNERS)}: the diffusion planner "
                                "(the paper's method), the two-piece expert, or the critic as a "
                                "greedy policy."),
    episodes: int = typer.Option(_E.episodes, help="Episodes to play."),
    seed: int = typer.Option(_E.seed, help="Run seed: episode i sees the pieces of (seed, i)."),
    max_steps: int = typer.Option(_E.max_steps, help="Placement cap per episode."),
    K: int = typer.Option(_E.K, "--K", help="Candidates per decision."),
    H: int = typer.Option(_E.H, "--H", help="Planning horizon (<= the denoiser's)."),
    S: int = typer.Option(_E.S, "--S", help="maskgit (v1) only: MaskGIT decoding steps "
                          "(--constraint "
                   "none); refused on another architecture."),
    tau: float = typer.Option(_E.tau, help="Sampling temperature."),
    constraint: str = typer.Option(_E.constraint, help=f"{_one_of(CONSTRAINTS)}: "
                                   "feasibility-masked autoregressive sampling, or unmasked "
                                   "decoding (v1: MaskGIT parallel decoding)."),
    rerank: str = typer.Option(_E.rerank, help=f"{_one_of(ALL_RERANKS)}: the section-2 score, "
                               "the critic's value, the rollout plus the z-scored critic; v2 "
                               "only: El-Tetris at the leaf, the MPC value (plan rewards + "
                               f"gamma^H x critic). v1 takes {_one_of(RERANKS)}."),
    alpha: float = typer.Option(_E.alpha, help="Hybrid weight of the z-scored critic."),
    death_penalty: float = typer.Option(_E.death_penalty,
                                        help="Rollout score cost of an imagined death."),
    oracle_pieces: bool = typer.Option(_E.oracle_pieces, "--oracle-pieces",
                                       help="Ablation: imagine the true future pieces."),
    expert_eval: str = typer.Option(_E.expert_eval, help=f"Board evaluation of --planner expert "
                                    f"({_one_of(EXPERT_EVALS)})."),
    denoiser: str = typer.Option(_E.denoiser, help="Denoiser checkpoint: a shipped name (v1, "
                                 "v2) or a path (default: the shipped default)."),
    dqn: str = typer.Option(_E.dqn, help="Critic checkpoint: a path (default: the shipped one)."),
    tetris_weights: str = typer.Option(_E.tetris_weights, help="Another tetris evaluation "
                                       "for --expert-eval tetris and --rerank score: a "
                                       "shipped name (surface: ready rows paid, holes "
                                       "dearer, survival from 13 rows; surface-tall, band, "
                                       "fitted, fitted-fast: docs/teacher.md) or a weights "
                                       "file like the shipped tetris_weights.json (default: "
                                       "that file)."),
    value: str = typer.Option(_E.value, help="causal (v2) only, --rerank value: the learned "
                              "value of the future, a shipped name (value) or a checkpoint "
                              "of `difftetris train-value` (default: the shipped one)."),
    precision: str = typer.Option(_E.precision, help=f"The plan model's "
                                  f"denoiser arithmetic ({_one_of(PRECISIONS)}): fp32 is the "
                                  "reference; bf16 is faster where the CPU has bf16 units and "
                                  "changes play."),
    compile: bool = typer.Option(_E.compile, "--compile/--no-compile",
                                 help="torch.compile the denoiser's passes (maskgit) or "
                                 "its one-token decode steps (causal); changes float results."),
    futures: int = typer.Option(_E.futures, help="causal (v2) only: imagined futures (the "
                                "pieces after n) "
                                "every candidate is scored under; its value is the mean. "
                                "--tail search up to H = 5 uses none, but they are still "
                                "drawn: there M only changes the planner's random stream."),
    gamma: float = typer.Option(_E.gamma, help="causal (v2) only, --rerank mpc: discount of "
                                "the plan's "
                                "rewards and of the critic's leaf value."),
    tail: str = typer.Option(_E.tail, help=f"causal (v2) only: {_one_of(TAILS)}: the known "
                             "prefix scored "
                             "exactly, minus the death penalty x the share of imagined futures "
                             "whose tail dies; or the board at the end of the tail scored "
                             "(the others: docs/design.md; search: the H - 2 unknown pieces "
                             "enumerated, nothing imagined, up to H = 5; past it the first two "
                             "enumerated and the rest from the futures)."),
    label: str = typer.Option(_E.label, help="Label of the run (the report's Configuration)."),
    workers: int = typer.Option(_E.workers, help="Episode processes (0 = all cores; with "
                                "--backend ray: Ray workers, 0 = all the cluster's CPUs)."),
    threads: int = typer.Option(_E.threads, help="Torch threads per process."),
    backend: str = typer.Option(_E.backend, help=f"Where episodes run ({_one_of(BACKENDS)}): "
                                "this machine's process pool, or Ray tasks on a cluster "
                                "(pip install -e '.[ray]'; see docs/cluster.md). Records are "
                                "identical either way."),
    address: str = typer.Option(_E.address, help="Ray cluster for --backend ray (host:port, "
                                "ray://host:port or auto; default: $RAY_ADDRESS, else the "
                                "cluster `ray start` began on this machine, else a new Ray "
                                "instance here)."),
    device: str = typer.Option(_E.device, help=DEVICE_HELP),
    resume: str = typer.Option(None, help="Continue an unfinished run by id (its options are "
                               "taken from the registry)."),
    db: str = typer.Option(DEFAULT_DB, help=DB_HELP),
    format: str = typer.Option(None, "--format", help=f"The closing summary "
                               f"({_one_of(OUTPUT_FORMATS)}): a few lines for a person, or one "
                               "line of JSON for scripts. Default: text when stdout is a "
                               "terminal, JSON when it is a pipe or a file."),
) -> None:
    """Play episodes with a planner and record every decision in the registry."""
    from ..evaluation.runner import evaluate

    if format is not None:
        _choice("--format", format, OUTPUT_FORMATS)
    else:
        format = "text" if sys.stdout.isatty() else "json"

    cfg = EvalConfig(planner=planner, episodes=episodes, seed=seed, max_steps=max_steps, K=K,
                     H=H, S=S, tau=tau, constraint=constraint, rerank=rerank, alpha=alpha,
                     death_penalty=death_penalty, oracle_pieces=oracle_pieces,
                     expert_eval=expert_eval, denoiser=denoiser, dqn=dqn, value=value,
                     tetris_weights=tetris_weights,
                     precision=precision, compile=compile, futures=futures, gamma=gamma, tail=tail,
                     label=label,
                     workers=workers, threads=threads, backend=backend, address=address,
                     device=device)
    summary = evaluate(cfg, db, resume=resume)
    if format == "json":
        typer.echo(json.dumps(summary))
    else:
        typer.echo(summary_text(summary, db, _stored_config(db, summary["run_id"])))


def _stored_config(db: str, run_id: str) -> dict[str, Any]:
    """The run's config as the registry holds it (a resumed run's, not the flags')."""
    from ..runs.registry import Registry

    with Registry(db, create=False) as registry:
        run = registry.get_run(run_id) or {}
    return json.loads(run.get("config") or "{}")


def summary_text(summary: dict[str, Any], db: str, config: dict[str, Any]) -> str:
    """The end of ``eval`` on a terminal: the run's few headline figures and the commands
    that look further (the table, a replay of an episode, the same summary as JSON)."""
    run_id = summary["run_id"]
    n = summary["episodes"]
    label = config.get("label")
    what = [config.get("planner", "?")]
    if config.get("planner") == "diffusion":
        what += [f"denoiser {config.get('denoiser') or 'default'}", f"K={config.get('K')}",
                 f"H={config.get('H')}", f"constraint {config.get('constraint')}",
                 f"rerank {config.get('rerank')}"]
    cap = config.get("max_steps")
    at_cap = f"{summary['at_cap']} of {n} episodes ({summary['pct_at_cap']:.0f}%)"
    if cap is not None:
        at_cap += f" reached the {cap}-placement cap"
    q_db = shlex.quote(db)
    lines = [
        f"{run_id}" + (f" ({label})" if label else "") + f": {n} episodes of "
        + ", ".join(what),
        f"  mean score   {summary['mean_score']:.1f}  (median {summary['median_score']:.1f}; "
        f"{summary['mean_steps']:.0f} placements per episode on average)",
        f"  at the cap   {at_cap}",
        f"  ms/decision  {summary['ms_per_decision']:.2f}",
        "Look further:",
        "  the run's row of the table:",
        f"    difftetris report --db {q_db} --run {run_id}",
        "  episode 0, decision by decision, in a browser:",
        f"    difftetris show {run_id} --episode 0 --html replay.html --db {q_db}",
        "This summary as one line of JSON (what a pipe gets): eval ... --format json",
    ]
    return "\n".join(lines)
