"""``report``, ``regret`` and ``show``: reading the registry (DESIGN.md §7-8).

``cli/__init__.py`` imports this module; its commands add themselves to ``cli.app.app``.
Results go to stdout (or ``--out``), notes to stderr, errors are ``UserError``.
"""

from __future__ import annotations

import sys
from pathlib import Path

import typer

from ..analysis.figures import GIF_FPS, GIF_MAX_FRAMES
from ..analysis.formats import FORMATS
from ..analysis.show import SHOW_TOP
from ..errors import UserError
from .app import DEFAULT_DB, _check_out_path, _choice, app

READ_DB_HELP = "Run registry (SQLite) to read."
FORMAT_HELP = "Output format: markdown, csv, latex or json."


def _open(db: str):
    from ..runs.registry import Registry

    return Registry(db, create=False)


def _emit(text: str, out: str | None) -> None:
    if out is None:
        typer.echo(text, nl=False)
        return
    path = _check_out_path(out)
    path.write_text(text)
    typer.echo(f"wrote {path}", err=True)


# ============================================================================ report
@app.command("report")
def report_cmd(
    db: str = typer.Option(DEFAULT_DB, help=READ_DB_HELP),
    format: str = typer.Option(FORMATS[0], "--format", help=FORMAT_HELP),
    label: list[str] = typer.Option(None, "--label", help="Report the latest complete run "
                                    "of this label (repeatable)."),
    run: list[str] = typer.Option(None, "--run", help="Report this eval run, whatever its "
                                  "status (repeatable); with --training-curves, draw this "
                                  "training run."),
    all_runs: bool = typer.Option(False, "--all", help="Every complete eval run, not only "
                                  "the latest of each label."),
    compare_paper: bool = typer.Option(False, "--compare-paper", help="Add the paper's "
                                       "published Table 1 figures beside ours."),
    out: str = typer.Option(None, help="Write the table to this file instead of stdout."),
    figures: str = typer.Option(None, help="Also write the figures (PNG) into this folder "
                                "(created if missing): masking effect, compute frontier, K "
                                "scaling, and the training curves when --db holds training "
                                "runs with metrics."),
    training_curves: str = typer.Option(None, "--training-curves", help="Instead of the "
                                        "table, draw the learning curves of training runs "
                                        "(train-denoiser, train-dqn) into this image (.png, "
                                        ".svg or .pdf): the runs named by --run, else every "
                                        "one in --db with metrics."),
    shipped: bool = typer.Option(False, "--shipped", help="With --training-curves: add the "
                                 "shipped checkpoints' curves from their JSON sidecars (then "
                                 "--db may be missing; a run in --db that trained a shipped "
                                 "checkpoint stands in for its sidecar)."),
) -> None:
    """The paper's Table 1 from the registry: one row per eval run (DESIGN §8).

    By default the latest complete eval run of each label, the paper's eight labels
    first. Every figure is computed from the episodes and decisions tables.
    """
    from ..analysis import formats as FM
    from ..analysis import table as TB

    if training_curves is not None:
        given = [flag for flag, on in (("--label", label), ("--all", all_runs),
                                       ("--compare-paper", compare_paper), ("--out", out),
                                       ("--figures", figures),
                                       ("--format", format != FORMATS[0])) if on]
        if given:
            raise UserError(f"--training-curves draws training runs and prints no table; it "
                            f"takes --db, --run and --shipped only (got {', '.join(given)})")
        _draw_training_curves(training_curves, db, run or (), shipped)
        return
    if shipped:
        raise UserError("--shipped goes with --training-curves")
    _choice("--format", format, FM.FORMATS)
    if out is not None:
        _check_out_path(out)
    with _open(db) as registry:
        runs = TB.select_runs(registry, labels=label or (), run_ids=run or (),
                             all_runs=all_runs)
        rows = TB.table_rows(registry, runs)
        if figures is not None:
            from ..analysis.figures import write_figures

            fig_dir = Path(figures)
            if fig_dir.exists() and not fig_dir.is_dir():
                raise UserError(f"--figures {fig_dir} is a file; give a folder")
            for path in write_figures(registry, runs, fig_dir):
                typer.echo(f"wrote {path}", err=True)
    _emit(FM.format_table(rows, format, compare_paper=compare_paper), out)


def _draw_training_curves(out: str, db: str, run_ids: list[str], shipped: bool) -> None:
    """``report --training-curves OUT``: check the path, open --db unless only the shipped
    sidecars are asked for and it is missing, draw."""
    from ..analysis.figures import write_training_curves

    path = Path(out)
    if path.suffix.lower() not in (".png", ".svg", ".pdf"):
        raise UserError(f"--training-curves {path} must end in .png, .svg or .pdf")
    if path.is_dir() or not path.parent.exists():
        raise UserError(f"--training-curves {path}: give a file in a folder that exists")
    if shipped and not run_ids and not Path(db).exists():
        write_training_curves(path, None, run_ids, shipped)
    else:
        with _open(db) as registry:
            write_training_curves(path, registry, run_ids, shipped)
    typer.echo(f"wrote {path}", err=True)


# ============================================================================ regret
@app.command("regret")
def regret_cmd(
    db: str = typer.Option(DEFAULT_DB, help=READ_DB_HELP),
    run: list[str] = typer.Option(None, "--run", help="Analyse this eval run (repeatable)."),
    label: list[str] = typer.Option(None, "--label", help="Analyse the latest complete run "
                                    "of this label (repeatable)."),
    format: str = typer.Option(FORMATS[0], "--format", help=FORMAT_HELP),
    out: str = typer.Option(None, help="Write the analysis to this file instead of stdout."),
) -> None:
    """Decision regret (paper §5.3): quantiles, share > 0 and > 10, by episode quartile,
    and the critic's rank correlation with rollout scores for runs with critic values.

    Without --run or --label: the latest complete eval run of each label.
    """
    from ..analysis import formats as FM
    from ..analysis import table as TB

    _choice("--format", format, FM.FORMATS)
    if out is not None:
        _check_out_path(out)
    with _open(db) as registry:
        runs = TB.select_runs(registry, labels=label or (), run_ids=run or ())
        rows = [TB.regret_row(registry, r) for r in runs]
    _emit(FM.format_regret(rows, format), out)


# ============================================================================ show
@app.command("show")
def show_cmd(
    run_id: str = typer.Argument(..., help="Eval run id (see `difftetris report --all`)."),
    episode: int = typer.Option(..., help="Episode index."),
    step: int = typer.Option(None, help="Decision step (0-based; default: the first "
                             "recorded). With --gif: the first frame."),
    gif: str = typer.Option(None, help="Write the episode as an animated GIF to this file."),
    html: str = typer.Option(None, "--html", help="Write the episode's replay page to this "
                             "file: one self-contained HTML file (board, candidates, scores; "
                             "step slider, play, arrow keys), opens from disk. With --step: "
                             "the step it opens at. See docs/replay.md."),
    max_frames: int = typer.Option(GIF_MAX_FRAMES, help="With --gif: at most this many "
                                   "decisions."),
    fps: float = typer.Option(GIF_FPS, help="With --gif: frames per second."),
    top: int = typer.Option(SHOW_TOP, help="Candidates listed (by rollout score; the chosen one "
                            "is always listed)."),
    db: str = typer.Option(DEFAULT_DB, help=READ_DB_HELP),
) -> None:
    """Render a recorded decision: the board before it, the pieces, the chosen placement,
    the top candidates' rollout and critic scores, and the regret."""
    if max_frames <= 0:
        raise UserError(f"--max-frames must be a positive integer (got {max_frames})")
    if not fps > 0:
        raise UserError(f"--fps must be > 0 (got {fps})")
    if top < 0:
        raise UserError(f"--top must be >= 0 (got {top})")
    if gif is not None and html is not None:
        raise UserError("give one of --gif and --html")
    for option, out_path in (("--gif", gif), ("--html", html)):
        if out_path is not None:
            _check_out_path(out_path, option)
    from ..analysis.show import load_episode, render_decision, step_index
    from ..analysis.table import episode_row as read_episode_row

    with _open(db) as registry:
        run, decisions = load_episode(registry, run_id, episode)
        episode_row = read_episode_row(registry, run_id, episode)
    index = step_index(decisions, step, run_id, episode)
    if html is not None:
        from ..analysis.replay import write_replay

        size = write_replay(html, run, episode_row, decisions, top=top, start=index)
        typer.echo(f"wrote {html} ({size / 1e6:.2f} MB, {len(decisions)} decisions, "
                   f"episode {episode}; open it in a browser)", err=True)
        return
    if gif is not None:
        from ..analysis.figures import write_episode_gif

        frames, first, last = write_episode_gif(gif, run, decisions, start=index,
                                                max_frames=max_frames, fps=fps)
        typer.echo(f"wrote {gif} ({frames} frames, episode {episode}, steps {first}..{last})",
                   err=True)
        return
    from rich.console import Console

    Console(file=sys.stdout, highlight=False).print(
        render_decision(run, episode_row, decisions, index, top=top))
