"""``difftetris train-value``: fit the learned value of the future on recorded games.

The games are any eval runs of any registry (``--run`` by id, ``--label`` for every run
of a label; ``--from-db`` is where they are, ``--db`` where this run is recorded). The
checkpoint's metadata names the runs and the sha256 of the records it learned from; the
sidecar (same stem, ``.json``) adds the per-epoch errors. ``--figure`` draws the
held-out calibration (``analysis.value_calibration``).
"""

from __future__ import annotations

import json

import typer

from ..planning.value.training import ValueTrainConfig
from .app import DB_HELP, DEFAULT_DB, _check_out_path, app, positive_ints

_V = ValueTrainConfig()


@app.command("train-value")
def train_value_cmd(
    run: list[str] = typer.Option([], "--run", help="An eval run whose games to learn from "
                                  "(repeat for more)."),
    label: list[str] = typer.Option([], "--label", help="Every eval run with this label "
                                    "(repeat for more)."),
    from_db: str = typer.Option(None, "--from-db", help="The registry holding the games "
                                "(default: --db)."),
    out: str = typer.Option("data/value.safetensors", help="Checkpoint path (safetensors); "
                            "a JSON sidecar with the same stem is written beside it."),
    db: str = typer.Option(DEFAULT_DB, help=DB_HELP),
    steps: int = typer.Option(_V.steps, help="The return's window N: V estimates the points "
                              "of the next N placements (a game that ends forfeits the rest)."),
    hidden: str = typer.Option(",".join(map(str, _V.hidden)), help="MLP widths, "
                               "comma-separated."),
    epochs: int = typer.Option(_V.epochs, help="Passes over the training examples."),
    batch_size: int = typer.Option(_V.batch_size, help="Examples per gradient step."),
    lr: float = typer.Option(_V.lr, help="AdamW learning rate (cosine decay to 0)."),
    weight_decay: float = typer.Option(_V.weight_decay, help="AdamW weight decay."),
    val_fraction: float = typer.Option(_V.val_fraction, help="Share of games held out."),
    seed: int = typer.Option(_V.seed, help="Seed of the weights, batch order and split."),
    threads: int = typer.Option(_V.threads, help="Torch threads."),
    figure: str = typer.Option(None, help="Write the held-out calibration figure (PNG) here."),
) -> None:
    """Fit V(board, c, n), the points of the next N placements, on recorded games."""
    from ..runs.value_data import run_train_value, sources_of

    widths = positive_ints("--hidden", hidden, "128,128")
    cfg = ValueTrainConfig(steps=steps, hidden=widths, epochs=epochs,
                           batch_size=batch_size, lr=lr, weight_decay=weight_decay,
                           val_fraction=val_fraction, seed=seed, threads=threads)
    cfg.validate()
    _check_out_path(out)
    if figure is not None:
        _check_out_path(figure)
    sources = sources_of(from_db or db, list(run), list(label))
    summary, games, fitted = run_train_value(cfg, sources, out, db)
    if figure is not None:
        from ..analysis.value_calibration import calibration_figure

        va = fitted.val_idx
        stats = calibration_figure(
            fitted.predictions[va], games.target[va], games.stack[va], games.left[va], figure,
            f"V (N={cfg.steps}) on {len(set(games.game[va].tolist()))} held-out games, "
            f"{len(va)} decisions")
        summary["calibration"] = {k: stats[k] for k in ("rmse", "bias", "r2", "corr")}
        summary["figure"] = figure
    typer.echo(json.dumps(summary))
