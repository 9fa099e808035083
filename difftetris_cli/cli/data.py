"""``difftetris gen-data``: teacher episodes -> training windows (defaults: ``GenDataConfig``)."""

from __future__ import annotations

import json
from pathlib import Path

import typer

from ..game.dataset import VARIANTS, GenDataConfig
from ..game.expert import EXPERT_EVALS
from .app import DB_HELP, DEFAULT_DB, _check_out_path, app

_G = GenDataConfig()


@app.command("gen-data")
def gen_data(
    episodes: int = typer.Option(_G.episodes, help="Teacher episodes to play."),
    max_steps: int = typer.Option(_G.max_steps, help="Placement cap per teacher episode."),
    horizon: int = typer.Option(_G.horizon, help="Window length H (actions per example)."),
    variant: str = typer.Option(_G.variant, help=f"{' or '.join(VARIANTS)}: loose keeps the top "
                                "20% of episodes and every window; strict the top 10% and only "
                                "windows adding no hole."),
    top_pct: float = typer.Option(_G.top_pct, help="Override the variant's top percent of "
                                  "episodes."),
    board_health: bool = typer.Option(_G.board_health, "--board-health/--no-board-health",
                                      help="Override the variant's hole filter."),
    expert_eval: str = typer.Option(_G.expert_eval, help=f"Expert board evaluation: "
                                    f"{' or '.join(EXPERT_EVALS)} (heuristic: DESIGN §2)."),
    death_penalty: float = typer.Option(_G.death_penalty, help="Expert's death penalty."),
    out: str = typer.Option(_G.out, help="Output .npz path."),
    db: str = typer.Option(DEFAULT_DB, help=DB_HELP),
    seed: int = typer.Option(_G.seed, help="Run seed (episode i uses (seed, i))."),
    workers: int = typer.Option(_G.workers, help="Processes playing teacher episodes "
                                "(0 = all cores)."),
) -> None:
    """Play expert episodes and save the best as H-step training windows."""
    from ..runs.jobs import run_gen_data

    cfg = GenDataConfig(episodes=episodes, max_steps=max_steps, horizon=horizon, variant=variant,
                        top_pct=top_pct, board_health=board_health, seed=seed,
                        expert_eval=expert_eval, death_penalty=death_penalty, workers=workers,
                        out=out)
    cfg.validate()
    if Path(out).parent != Path("data"):  # the default folder is created once --db is checked
        _check_out_path(out)
    typer.echo(json.dumps(run_gen_data(cfg, db)))
