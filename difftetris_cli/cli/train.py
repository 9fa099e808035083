"""``difftetris train-denoiser``: the imitation objective of a denoiser architecture on a
teacher dataset. Defaults come from ``DenoiserTrainConfig`` and the architecture's own
model config (its record's ``model_config``: maskgit ``DenoiserConfig``, causal
``PlanModelV2Config``)."""

from __future__ import annotations

import json
from dataclasses import fields

import typer

from ..planning.architectures import ARCH_NAMES, ARCHITECTURES, architecture
from ..planning.denoiser_training import DenoiserTrainConfig
from .app import DB_HELP, DEFAULT_DB, DEVICE_HELP, _check_out_path, app

_T = DenoiserTrainConfig()
ARCH_OPTIONS = {"d_model": "d_model", "layers": "n_layers", "heads": "n_heads", "ff": "d_ff",
                "dropout": "dropout"}
"""Command-line name -> architecture config field (left unset: the architecture's default)."""


def _arch_defaults(field: str) -> str:
    """Each architecture's default of a model field, for the help text (the model configs
    are imported, with torch, only when the help is shown)."""
    out = []
    for a in ARCHITECTURES.values():
        default = getattr(a.model_config()(), field, None)
        if default is not None:
            out.append(f"{a.name} {default}")
    return ", ".join(out)


@app.command("train-denoiser")
def train_denoiser(
    data: str = typer.Option(_T.data, help="Dataset from gen-data."),
    out: str = typer.Option(_T.out, help="Checkpoint path."),
    arch: str = typer.Option(_T.arch, help="Architecture (" + ", ".join(
        f"{a.name} = {a.shipped}: {a.summary}" for a in ARCHITECTURES.values())
        + "); the shipped names stand for theirs."),
    epochs: int = typer.Option(_T.epochs, help="Training epochs."),
    batch_size: int = typer.Option(_T.batch_size, help="Batch size."),
    lr: float = typer.Option(_T.lr, help="AdamW learning rate."),
    weight_decay: float = typer.Option(_T.weight_decay, help="AdamW weight decay."),
    grad_clip: float = typer.Option(_T.grad_clip, help="Gradient-norm clip."),
    val_frac: float = typer.Option(_T.val_frac, help="Held-out fraction (split by episode)."),
    warmup_steps: int = typer.Option(_T.warmup_steps, help="Linear learning-rate warm-up "
                                     "(optimizer steps), then cosine decay."),
    horizon: int = typer.Option(_T.horizon, help="Model horizon (default: the dataset's)."),
    d_model: int = typer.Option(None, help=f"Transformer width d ({_arch_defaults('d_model')})."),
    layers: int = typer.Option(None, help=f"Transformer layers ({_arch_defaults('n_layers')})."),
    heads: int = typer.Option(None, help=f"Attention heads ({_arch_defaults('n_heads')})."),
    ff: int = typer.Option(None, help=f"Feed-forward width ({_arch_defaults('d_ff')})."),
    dropout: float = typer.Option(None, help=f"Dropout ({_arch_defaults('dropout')})."),
    seed: int = typer.Option(_T.seed, help="Seed (initialisation, split, masking, batches)."),
    threads: int = typer.Option(_T.threads, help="Torch threads (0 = all cores)."),
    device: str = typer.Option(_T.device, help=DEVICE_HELP),
    max_minutes: float = typer.Option(_T.max_minutes, help="Stop after this many minutes "
                                      "(whole epochs)."),
    init: str = typer.Option(_T.init, help="Start from this denoiser checkpoint's weights "
                             "(a shipped name such as v1 or v2, or a path; same "
                             "architecture) instead of a fresh initialisation."),
    db: str = typer.Option(DEFAULT_DB, help=DB_HELP),
) -> None:
    """Train a plan model (maskgit: the MaskGIT objective of DESIGN §4; causal: teacher
    forcing)."""
    from ..errors import check_choice
    from ..runs.jobs import run_train_denoiser

    check_choice("arch", arch, ARCH_NAMES)
    given = {"d_model": d_model, "layers": layers, "heads": heads, "ff": ff, "dropout": dropout}
    model_cls = architecture(arch).model_config()
    known = {f.name for f in fields(model_cls)}
    model = model_cls(**{ARCH_OPTIONS[k]: v for k, v in given.items()
                         if v is not None and ARCH_OPTIONS[k] in known})
    cfg = DenoiserTrainConfig(data=data, out=out, arch=arch, epochs=epochs,
                              batch_size=batch_size, lr=lr, weight_decay=weight_decay,
                              grad_clip=grad_clip, val_frac=val_frac, warmup_steps=warmup_steps,
                              horizon=horizon, seed=seed, threads=threads, device=device,
                              max_minutes=max_minutes, init=init, model=model)
    cfg.validate()
    _check_out_path(out)
    typer.echo(json.dumps(run_train_denoiser(cfg, db)))
