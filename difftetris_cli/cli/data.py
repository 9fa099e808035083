"""``difftetris gen-data``: teacher episodes -> training windows."""

from __future__ import annotations

import json
from pathlib import Path

import typer

from ..errors import UserError
from ..game import engine as T
from .app import DB_HELP, DEFAULT_DB, _check_out_path, _choice, _positive, app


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
    from ..experiments.pipelines import run_gen_data
    from ..game.dataset import GenDataConfig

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
