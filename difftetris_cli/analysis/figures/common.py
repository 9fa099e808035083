"""What the figures share: the canvas (Agg, no display), the figure rows read from the
registry, how a figure names an architecture and colours a rerank, the log axes, and
``ReportFigure``, the record of one figure ``report --figures`` writes.

Runs are picked for the paper's figures by their configuration (constraint, rerank, H,
K), never by their label, and their architecture comes from their stored config
(``stored_arch``). Error bars are the report's 95% percentile-bootstrap CIs over
episodes (of the mean score, and of the share of episodes at the cap). A figure with
no matching run says so in the picture.
"""

from __future__ import annotations

import json
import math
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from ...evaluation.config import stored_arch
from ...planning.architectures import ARCHITECTURES
from ...runs.registry import Registry
from .. import statistics as ST
from .. import table as TB

DPI = 120
ARCH_NAMES = {a.name: f"{a.shipped} ({a.name})" for a in ARCHITECTURES.values()}
"""How a figure names each plan-model architecture (its shipped checkpoint, its name)."""
OTHER_ARCH = "no plan model"
"""The group of runs without one (``--planner expert`` or ``dqn``)."""
ARCH_ORDER = (*ARCHITECTURES, None)
PAPER_ARCH = next(iter(ARCHITECTURES))
"""The paper's architecture (the table's first): drawn with hollow markers, the rest filled."""

PAPER_H = 8
"""The horizon of the paper's masking and K-scaling figures."""

RERANK_COLORS = {"heuristic": "#1f77b4", "dqn": "#d62728", "hybrid": "#9467bd",
                 "eltetris": "#ff7f0e", "mpc": "#8c564b"}


def arch_name(arch: str | None) -> str:
    """The display name of an architecture (``v1 (maskgit)``, ``v2 (causal)``)."""
    return ARCH_NAMES.get(arch, arch) if arch is not None else OTHER_ARCH


def run_config(run: dict[str, Any]) -> dict[str, Any]:
    """A ``runs`` row's stored config (an empty dict when it has none or it is not JSON)."""
    try:
        cfg = json.loads(run.get("config") or "{}")
    except ValueError:
        return {}
    return cfg if isinstance(cfg, dict) else {}


def run_arch(run: dict[str, Any]) -> str | None:
    """The plan-model architecture of an eval run, from its stored config (None when the
    run used no plan model). The label plays no part."""
    return stored_arch(run_config(run))


def figure_rows(registry: Registry, runs: Sequence[dict[str, Any]]) -> list[dict[str, Any]]:
    """Table rows plus ``arch``, ``cap`` (the stored max_steps), ``pct_cap`` (% of episodes
    ended by the cap, termination ``max_steps``) and its CI ``pct_cap_low`` /
    ``pct_cap_high``."""
    rows = []
    for run in runs:
        row = TB.run_row(registry, run)
        eps = TB.episodes_frame(registry, run["run_id"])
        at_cap = 100.0 * (eps["termination"].to_numpy() == "max_steps")
        row["pct_cap"] = float(at_cap.mean()) if len(at_cap) else math.nan
        row["pct_cap_low"], row["pct_cap_high"] = ST.bootstrap_ci(at_cap)
        row["arch"] = run_arch(run)
        row["cap"] = run_config(run).get("max_steps")
        rows.append(row)
    return rows



@dataclass(frozen=True)
class ReportFigure:
    """One figure of ``report --figures``: its file name and ``write(registry, runs, rows,
    path)``, which draws it from the selected runs (``rows`` are their ``figure_rows``,
    shared by every figure: read them, never change them) and returns the path, or None
    when the registry holds nothing it draws (then it writes no file)."""

    file: str
    write: Callable[[Registry, Sequence[dict[str, Any]], list[dict[str, Any]], Path],
                    Path | None]


def new_figure(ncols: int, width: float = 10.0, height: float = 4.2) -> tuple[Any, list]:
    fig = blank_figure(width, height)
    axes = [fig.add_subplot(1, ncols, i + 1) for i in range(ncols)]
    return fig, axes


def blank_figure(width: float, height: float):
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(width, height), dpi=DPI)
    FigureCanvasAgg(fig)
    return fig


def save(fig, path: str | Path) -> Path:
    fig.savefig(path)
    return Path(path)


def finite(v: Any) -> bool:
    return v is not None and isinstance(v, int | float) and math.isfinite(v)


def err_bar(row: dict[str, Any], value: str, low: str, high: str) -> tuple[float, float]:
    v, lo, hi = row[value], row[low], row[high]
    if not all(finite(x) for x in (v, lo, hi)):
        return 0.0, 0.0
    return max(0.0, v - lo), max(0.0, hi - v)


def no_data(ax, what: str) -> None:
    ax.text(0.5, 0.5, f"no run in the registry with\n{what}", ha="center", va="center",
            transform=ax.transAxes, fontsize=9, color="0.4")
    ax.set_xticks([])
    ax.set_yticks([])


def _minor_tick(value: float, _pos: int) -> str:
    """Label the 2x and 5x minor ticks of a log axis (the others stay unlabelled)."""
    if value <= 0:
        return ""
    lead = value / 10 ** math.floor(math.log10(value) + 1e-9)
    return f"{value:g}" if round(lead) in (2, 5) else ""


def log_axis(axis) -> None:
    """Plain numbers (1, 10, 100, and the 2x / 5x between) on a log-scaled axis."""
    from matplotlib.ticker import FuncFormatter

    axis.set_major_formatter(FuncFormatter(lambda v, _: f"{v:g}"))
    axis.set_minor_formatter(FuncFormatter(_minor_tick))


def score_axis(ax, rows: Sequence[dict[str, Any]], headroom: float = 2.5) -> None:
    """Mean score on a log scale, so runs that score tens and runs that score thousands
    are both readable on one axis: a plain log axis from half the lowest CI bound when
    every mean and bound is positive, else one that keeps 0 (linear below 1)."""
    lows = [r["ci_low"] if finite(r["ci_low"]) else r["mean"] for r in rows]
    highs = [r["ci_high"] if finite(r["ci_high"]) else r["mean"] for r in rows]
    top = max(max(highs), 1.0) * headroom
    if min(lows + [r["mean"] for r in rows]) > 0:
        ax.set_yscale("log")
        ax.set_ylim(min(lows) / 2.0, top)
    else:
        ax.set_yscale("symlog", linthresh=1.0, linscale=0.4)
        ax.set_ylim(0, top)
    log_axis(ax.yaxis)
    ax.tick_params(axis="y", which="minor", labelsize=6)


def rerank_color(row: dict[str, Any]) -> str:
    return RERANK_COLORS.get(row.get("rerank") or "", "#7f7f7f")


def archs_of(rows: Iterable[dict[str, Any]]) -> list[str | None]:
    present = {r.get("arch") for r in rows}
    return [a for a in ARCH_ORDER if a in present] + sorted(
        a for a in present if a not in ARCH_ORDER)


def pick(rows: Sequence[dict[str, Any]], arch: str | None, constraint: str, rerank: str,
         H: int, K: int | None = None) -> dict[str, Any] | None:
    """The run of ``arch`` with this configuration (the largest K when ``K`` is None;
    the first such row when several)."""
    match = [r for r in rows if r.get("arch") == arch and r.get("constraint") == constraint
             and r.get("rerank") == rerank and r.get("H") == H and finite(r.get("mean"))
             and (K is None or r.get("K") == K)]
    if not match:
        return None
    top = max(r["K"] or 0 for r in match)
    return next(r for r in match if (r["K"] or 0) == top)


def needs_log_scale(means: Sequence[float]) -> bool:
    """Means more than 20x apart (a planner at 8,000 points and one at 20 on one panel)."""
    means = [m for m in means if finite(m)]
    return bool(means) and min(means) > 0 and max(means) > 20 * min(means)


def mean_score_axis(ax, means: Sequence[float]) -> None:
    """Label a mean-score axis; a log scale where ``needs_log_scale``."""
    if needs_log_scale(means):
        ax.set_yscale("log")
    ax.set_ylabel("mean episode score (95% bootstrap CI)"
                  + (", log scale" if ax.get_yscale() == "log" else ""))
