"""``difftetris improve``: rounds of policy improvement (``evaluation.improve``).

Round 0 plays the base planner; each later round fits the value on every earlier round's
games and plays ``--rerank value`` with it. One line of JSON per round on stdout.
"""

from __future__ import annotations

import json

import typer

from ..evaluation.config import BACKENDS, EvalConfig
from ..evaluation.improve import ImproveConfig
from ..planning.value.training import ValueTrainConfig
from .app import DB_HELP, DEFAULT_DB, app, positive_ints

_E, _I, _V = EvalConfig(), ImproveConfig(), ValueTrainConfig()


@app.command("improve")
def improve_cmd(
    rounds: int = typer.Option(_I.rounds, help="Rounds to play now (each continues from the "
                               "registry's last round)."),
    prefix: str = typer.Option(_I.prefix, help="The rounds' label prefix: round r's games "
                               "are the eval run labelled 'PREFIX round r'."),
    out_dir: str = typer.Option(_I.out_dir, help="Where the rounds' value checkpoints go."),
    denoiser: str = typer.Option("tetris", help="The plan model of every round."),
    K: int = typer.Option(_E.K, "--K", help="Candidates per decision."),
    H: int = typer.Option(4, "--H", help="Horizon of the value rounds (1 and later)."),
    futures: int = typer.Option(_E.futures, help="Imagined futures per candidate."),
    base_rerank: str = typer.Option(_I.base_rerank, help="Round 0's rerank."),
    base_tail: str = typer.Option(_I.base_tail, help="Round 0's tail."),
    base_H: int = typer.Option(_I.base_H, "--base-H", help="Round 0's horizon."),
    base_run: str = typer.Option(None, help="An eval run of --db (its id, or a label: its "
                                 "latest run) to stand as round 0 (its "
                                 "finished games are the first data) instead of playing "
                                 "the base planner."),
    episodes: int = typer.Option(20, help="Games per round."),
    max_steps: int = typer.Option(_E.max_steps, help="Placement cap of a game."),
    seed: int = typer.Option(_E.seed, help="Seed of every round (rounds compare paired)."),
    steps: int = typer.Option(_V.steps, help="The value's window N (placements)."),
    epochs: int = typer.Option(_V.epochs, help="Value training epochs."),
    hidden: str = typer.Option(",".join(map(str, _V.hidden)), help="Value MLP widths."),
    workers: int = typer.Option(_E.workers, help="Episode processes (or Ray workers)."),
    threads: int = typer.Option(_E.threads, help="Torch threads per process."),
    backend: str = typer.Option(_E.backend, help=f"Where games run ({', '.join(BACKENDS)})."),
    address: str = typer.Option(_E.address, help="Ray cluster for --backend ray."),
    db: str = typer.Option(DEFAULT_DB, help=DB_HELP),
) -> None:
    """Rounds of policy improvement: the planner's own games train the next value."""
    from ..evaluation.improve import improve

    base = EvalConfig(denoiser=denoiser, K=K, H=H, futures=futures, episodes=episodes,
                      max_steps=max_steps, seed=seed, workers=workers, threads=threads,
                      backend=backend, address=address)
    vcfg = ValueTrainConfig(steps=steps, epochs=epochs,
                            hidden=positive_ints("--hidden", hidden, "128,128"))
    cfg = ImproveConfig(rounds=rounds, prefix=prefix, out_dir=out_dir, base_rerank=base_rerank,
                        base_tail=base_tail, base_H=base_H, base_run=base_run, value=vcfg)
    for summary in improve(cfg, base, db):
        typer.echo(json.dumps(summary))
