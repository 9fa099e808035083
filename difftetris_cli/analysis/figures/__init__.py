"""The report's figures, drawn from the registry with matplotlib (Agg, no display): one
module per figure, each with its question in its docstring and title.

* ``masking.py``: ``masking_effect.png``, does the feasibility mask help, and does
  reranking by the DQN critic hurt?
* ``frontier.py``: ``compute_frontier.png``, which settings buy the most score per
  millisecond?
* ``kscaling.py``: ``k_scaling.png``, do more candidates (K) buy more score, and what do
  they cost?
* ``training.py``: ``training_curves.png`` (also ``report --training-curves``), did
  training converge?
* ``horizon.py``: ``score_horizon.png``, does looking further ahead buy points?
* ``rounds.py``: ``improve_rounds.png``, does each round of ``difftetris improve`` play
  better (score and tetris share per round, with CIs)?
* ``gif.py``: ``show RUN --gif``, an episode as an animated GIF.
* ``common.py``: what they share (canvas, figure rows, names, colours, log axes,
  ``ReportFigure``).

To add a figure to ``report --figures``: write ``figures/<name>.py`` with its figure
function and ``FIGURE = ReportFigure(file name, write)``, and add it to ``REPORT_FIGURES``.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any

from ...runs.registry import Registry
from . import frontier, horizon, kscaling, masking, rounds, training
from .common import (
    ARCH_NAMES,
    ARCH_ORDER,
    DPI,
    OTHER_ARCH,
    PAPER_ARCH,
    PAPER_H,
    ReportFigure,
    arch_name,
    blank_figure,
    figure_rows,
    new_figure,
    run_arch,
    run_config,
    save,
)
from .frontier import (
    FRONTIER_FIGURE,
    LABEL_OFFSETS,
    compute_frontier,
    frontier_figure,
    pareto_front,
    place_labels,
)
from .gif import GIF_FPS, GIF_MAX_FRAMES, episode_gif, write_episode_gif
from .horizon import (
    HORIZON_FIGURE,
    SERIES_KEYS,
    horizon_figure,
    horizon_series,
    write_horizon_figure,
)
from .kscaling import K_SCALING_FIGURE, k_scaling, k_scaling_figure
from .masking import MASKING_FIGURE, MASKING_ROLES, masking_effect, masking_figure
from .training import (
    BOOKKEEPING,
    CURVE_KEYS,
    PANEL_TITLES,
    ROW_TITLES,
    TRAINING_COMMANDS,
    TRAINING_FIGURE,
    X_LABELS,
    Curves,
    registry_curves,
    shipped_curves,
    training_curves,
    training_figure,
    write_training_curves,
)

REPORT_FIGURES: tuple[ReportFigure, ...] = (masking.FIGURE, frontier.FIGURE, kscaling.FIGURE,
                                            training.FIGURE, horizon.FIGURE, rounds.FIGURE)
"""What ``report --figures`` writes, in this order (a figure with nothing to draw is left
out, except the paper's three, which say so in the picture)."""
FIGURE_NAMES = (MASKING_FIGURE, FRONTIER_FIGURE, K_SCALING_FIGURE)
"""The paper's three figures, always written."""


def write_figures(registry: Registry, runs: Sequence[dict[str, Any]],
                  out_dir: str | Path) -> list[Path]:
    """Write ``REPORT_FIGURES`` of ``runs`` into ``out_dir`` (created if missing): the paper's
    three PNGs, the training curves when the registry holds training runs with metrics, the
    horizon figure when some series of runs has two horizons. Return the paths written."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    rows = figure_rows(registry, runs)
    written = (figure.write(registry, runs, rows, out / figure.file) for figure in REPORT_FIGURES)
    return [path for path in written if path is not None]


__all__ = [
    "ARCH_NAMES", "ARCH_ORDER", "BOOKKEEPING", "CURVE_KEYS", "DPI", "FIGURE_NAMES",
    "FRONTIER_FIGURE", "GIF_FPS", "GIF_MAX_FRAMES", "HORIZON_FIGURE", "K_SCALING_FIGURE",
    "LABEL_OFFSETS", "MASKING_FIGURE", "MASKING_ROLES", "OTHER_ARCH", "PANEL_TITLES",
    "PAPER_ARCH", "PAPER_H", "REPORT_FIGURES", "ROW_TITLES", "SERIES_KEYS", "TRAINING_COMMANDS",
    "TRAINING_FIGURE", "X_LABELS", "Curves", "ReportFigure", "arch_name", "blank_figure",
    "compute_frontier", "episode_gif", "figure_rows", "frontier_figure", "horizon_figure",
    "horizon_series", "k_scaling", "k_scaling_figure", "masking_effect", "masking_figure",
    "new_figure", "pareto_front", "place_labels", "registry_curves", "run_arch", "run_config",
    "save", "shipped_curves", "training_curves", "training_figure", "write_episode_gif",
    "write_figures", "write_horizon_figure", "write_training_curves",
]
