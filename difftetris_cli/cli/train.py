"""``difftetris train-denoiser``: the MaskGIT objective on a teacher dataset."""

from __future__ import annotations

import json

import typer

from ..errors import UserError
from .app import DB_HELP, DEFAULT_DB, _check_out_path, _positive, app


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
    from ..experiments.pipelines import DenoiserTrainConfig, run_train_denoiser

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
