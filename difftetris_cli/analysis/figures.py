"""The report's figures, drawn from the registry with matplotlib (Agg, no display).

Each figure answers one question, and its title asks it:

* ``masking_effect.png``: does the feasibility mask help, and does reranking by the DQN
  critic hurt? Mean score of No mask + heuristic, Mask + heuristic and Mask + DQN at H=8,
  one panel per plan-model architecture (each on its own scale).
* ``compute_frontier.png``: which settings buy the most score per millisecond? Mean score
  (log scale, so v1's tens and v2's thousands share one axis) and the share of episodes
  that reach the placement cap against ms per decision (log), every reported run, the
  Pareto frontier (faster and better) drawn as a step line. Points carry numbers; a key
  beside the panels names each run.
* ``k_scaling.png``: do more candidates (K) buy more score, and what do they cost? Mean
  score and ms per decision against K for Mask + heuristic at H=8, one line per
  architecture.
* ``training_curves.png`` (``write_training_curves``): did training converge? The
  per-epoch (plan models) and per-interval (critic) metrics of training runs, from the
  registry's ``metrics`` table or the shipped checkpoints' JSON sidecars.

Runs are picked for the paper's figures by their configuration (constraint, rerank, H,
K), never by their label, and their architecture comes from their stored config
(``stored_arch``). Error bars are the report's 95% percentile-bootstrap CIs over
episodes (of the mean score, and of the share of episodes at the cap). A figure with
no matching run says so in the picture.
"""

from __future__ import annotations

import json
import math
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from .. import weights as W
from ..errors import UserError
from ..evaluation.config import stored_arch
from ..game import engine as EN
from ..planning.architectures import ARCHITECTURES
from ..runs.registry import Registry
from . import formats as FM
from . import statistics as ST
from . import table as TB

FIGURE_NAMES = ("masking_effect.png", "compute_frontier.png", "k_scaling.png")
TRAINING_FIGURE = "training_curves.png"
"""What ``report --figures`` also writes when the registry holds training runs with metrics."""
DPI = 120
GIF_FPS = 4.0
"""Frames per second of ``show --gif``."""
GIF_MAX_FRAMES = 300
"""Decisions ``show --gif`` animates at most (a 2000-step episode would be a huge file)."""

ARCH_NAMES = {a.name: f"{a.shipped} ({a.name})" for a in ARCHITECTURES.values()}
"""How a figure names each plan-model architecture (its shipped checkpoint, its name)."""
OTHER_ARCH = "no plan model"
"""The group of runs without one (``--planner expert`` or ``dqn``)."""
ARCH_ORDER = (*ARCHITECTURES, None)
PAPER_ARCH = next(iter(ARCHITECTURES))
"""The paper's architecture (the table's first): drawn with hollow markers, the rest filled."""

MASKING_ROLES = (("none", "heuristic", "No mask\n+ heuristic"),
                 ("mask", "heuristic", "Mask\n+ heuristic"),
                 ("mask", "dqn", "Mask\n+ DQN critic"))
"""(constraint, rerank, tick text) of the masking figure's bars, all at ``PAPER_H``."""
PAPER_H = 8
"""The horizon of the paper's masking and K-scaling figures."""

_RERANK_COLORS = {"heuristic": "#1f77b4", "dqn": "#d62728", "hybrid": "#9467bd",
                  "eltetris": "#ff7f0e", "mpc": "#8c564b"}
_FRONTIER_COLOR = "#2ca02c"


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


LABEL_OFFSETS = [(dx * r, dy * r) for r in (1, 2, 3, 4.5, 6, 8, 10, 13)
                 for dx, dy in ((1, 1), (1, -1), (-1, 1), (-1, -1), (1, 0), (-1, 0), (0, 1),
                                (0, -1), (2, 1), (-2, 1), (2, -1), (-2, -1))]
"""Offsets (units of 6 points) tried in turn for a label, nearest first."""


def _overlap(a, b) -> float:
    w = min(a.x1, b.x1) - max(a.x0, b.x0)
    h = min(a.y1, b.y1) - max(a.y0, b.y0)
    return w * h if w > 0 and h > 0 else 0.0


def place_labels(ax, points: Sequence[tuple[float, float]], texts: Sequence[str],
                 fontsize: float = 7) -> list:
    """Annotate each point with its text where the text overlaps no label placed before it,
    no other point and stays inside the axes (greedy, nearest free offset first; where no
    offset is free, the one with the least overlap). A thin leader line joins a label
    that had to move away to its point. Returns the annotations."""
    fig = ax.figure
    renderer = fig.canvas.get_renderer()
    disp = ax.transData.transform(np.asarray(points, dtype=np.float64))
    frame = ax.get_window_extent(renderer)
    placed: list = []
    out = []
    scale = fig.dpi / 72.0
    for (px, py), text, (x, y) in zip(disp, texts, points, strict=True):
        best, best_cost = None, None
        for dx, dy in LABEL_OFFSETS:
            ann = ax.annotate(text, (x, y), xytext=(dx * 6, dy * 6), textcoords="offset points",
                              fontsize=fontsize, ha="left" if dx >= 0 else "right",
                              va="bottom" if dy >= 0 else "top")
            # a margin of a few points, so that short labels side by side ("6" "4") do
            # not read as one
            box = ann.get_window_extent(renderer).expanded(1.05, 1.15).padded(2.0 * scale)
            outside = not (frame.x0 <= box.x0 and box.x1 <= frame.x1 and frame.y0 <= box.y0
                           and box.y1 <= frame.y1)
            cost = (sum(_overlap(box, b) for b in placed)
                    + sum(box.width * box.height * 0.2 for qx, qy in disp
                          if box.contains(qx, qy))
                    + (1e9 if outside else 0.0))
            if best_cost is None or cost < best_cost:
                if best is not None:
                    best[0].remove()
                best, best_cost = (ann, box, dx, dy), cost
                if cost == 0.0:
                    break
            else:
                ann.remove()
        ann, box, dx, dy = best
        if max(abs(dx), abs(dy)) * 6 * scale > 20:  # moved away: a leader line
            tx, ty = ax.transData.inverted().transform((px + dx * 6 * scale,
                                                         py + dy * 6 * scale))
            ax.plot([x, tx], [y, ty], lw=0.5, color="0.6", zorder=1)
        placed.append(box)
        out.append(ann)
    return out


def _new_figure(ncols: int, width: float = 10.0, height: float = 4.2) -> tuple[Any, list]:
    fig = _blank_figure(width, height)
    axes = [fig.add_subplot(1, ncols, i + 1) for i in range(ncols)]
    return fig, axes


def _blank_figure(width: float, height: float):
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(width, height), dpi=DPI)
    FigureCanvasAgg(fig)
    return fig


def _save(fig, path: str | Path) -> Path:
    fig.savefig(path)
    return Path(path)


def _finite(v: Any) -> bool:
    return v is not None and isinstance(v, int | float) and math.isfinite(v)


def _err(row: dict[str, Any], value: str, low: str, high: str) -> tuple[float, float]:
    v, lo, hi = row[value], row[low], row[high]
    if not all(_finite(x) for x in (v, lo, hi)):
        return 0.0, 0.0
    return max(0.0, v - lo), max(0.0, hi - v)


def _no_data(ax, what: str) -> None:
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


def _log_axis(axis) -> None:
    """Plain numbers (1, 10, 100, and the 2x / 5x between) on a log-scaled axis."""
    from matplotlib.ticker import FuncFormatter

    axis.set_major_formatter(FuncFormatter(lambda v, _: f"{v:g}"))
    axis.set_minor_formatter(FuncFormatter(_minor_tick))


def _score_axis(ax, rows: Sequence[dict[str, Any]], headroom: float = 2.5) -> None:
    """Mean score on a log scale, so runs that score tens and runs that score thousands
    are both readable on one axis: a plain log axis from half the lowest CI bound when
    every mean and bound is positive, else one that keeps 0 (linear below 1)."""
    lows = [r["ci_low"] if _finite(r["ci_low"]) else r["mean"] for r in rows]
    highs = [r["ci_high"] if _finite(r["ci_high"]) else r["mean"] for r in rows]
    top = max(max(highs), 1.0) * headroom
    if min(lows + [r["mean"] for r in rows]) > 0:
        ax.set_yscale("log")
        ax.set_ylim(min(lows) / 2.0, top)
    else:
        ax.set_yscale("symlog", linthresh=1.0, linscale=0.4)
        ax.set_ylim(0, top)
    _log_axis(ax.yaxis)
    ax.tick_params(axis="y", which="minor", labelsize=6)


def _color(row: dict[str, Any]) -> str:
    return _RERANK_COLORS.get(row.get("rerank") or "", "#7f7f7f")


def _archs(rows: Iterable[dict[str, Any]]) -> list[str | None]:
    present = {r.get("arch") for r in rows}
    return [a for a in ARCH_ORDER if a in present] + sorted(
        a for a in present if a not in ARCH_ORDER)


def _pick(rows: Sequence[dict[str, Any]], arch: str | None, constraint: str, rerank: str,
          H: int, K: int | None = None) -> dict[str, Any] | None:
    """The run of ``arch`` with this configuration (the largest K when ``K`` is None;
    the first such row when several)."""
    match = [r for r in rows if r.get("arch") == arch and r.get("constraint") == constraint
             and r.get("rerank") == rerank and r.get("H") == H and _finite(r.get("mean"))
             and (K is None or r.get("K") == K)]
    if not match:
        return None
    top = max(r["K"] or 0 for r in match)
    return next(r for r in match if (r["K"] or 0) == top)


# ---------------------------------------------------------------------------- masking
def masking_figure(rows: Sequence[dict[str, Any]]):
    """Bars of mean score (bootstrap CI) per masking configuration, one panel per
    architecture; each bar's tick also gives its share of episodes at the cap."""
    archs = [a for a in _archs(rows) if a is not None
             and any(_pick(rows, a, c, rr, PAPER_H) for c, rr, _ in MASKING_ROLES)]
    fig, axes = _new_figure(max(1, len(archs)), width=5.2 * max(1, len(archs)) + 0.6,
                            height=4.4)
    if not archs:
        _no_data(axes[0], "a diffusion planner at H=8 (constraint none or mask,\n"
                          "rerank heuristic or dqn)")
    for ax, arch in zip(axes, archs, strict=False):
        picked = [(text, _pick(rows, arch, c, rr, PAPER_H)) for c, rr, text in MASKING_ROLES]
        x = np.arange(len(picked))
        values = [r["mean"] if r else 0.0 for _, r in picked]
        errs = np.array([_err(r, "mean", "ci_low", "ci_high") if r else (0.0, 0.0)
                         for _, r in picked]).T
        ax.bar(x, values, yerr=errs, capsize=5, alpha=0.85, edgecolor="black", linewidth=0.6,
               color=[_color(r) if r else "white" for _, r in picked],
               hatch=[("//" if r and r["constraint"] == "none" else "") for _, r in picked])
        ticks = [f"{text}\n(not run)" if r is None else
                 f"{text}\nmean {v:.3g}\n{r['pct_cap']:.0f}% at cap, n={r['episodes']}"
                 for (text, r), v in zip(picked, values, strict=True)]
        ax.set_xticks(x, ticks, fontsize=7)
        found = [r for _, r in picked if r is not None]
        same = [f"{k}={found[0][key]}" for k, key in (("K", "K"), ("cap", "cap"))
                if len({r[key] for r in found}) == 1]
        ax.set_title(arch_name(arch) + (f"  ({', '.join(same)})" if same else ""),
                     fontsize=10)
        ax.set_ylabel("mean episode score")
        ax.set_ylim(bottom=0)
        ax.grid(axis="y", alpha=0.3)
    fig.suptitle("Does the feasibility mask help, and does reranking by the DQN critic hurt?"
                 f"\nmean episode score at H={PAPER_H} (95% bootstrap CI), each "
                 "architecture on its own scale", fontsize=10)
    fig.tight_layout()
    return fig


def masking_effect(rows: Sequence[dict[str, Any]], path: str | Path) -> Path:
    """Draw ``masking_figure`` into ``path`` (a PNG); return the path."""
    return _save(masking_figure(rows), path)


# ---------------------------------------------------------------------------- frontier
def pareto_front(xs: Sequence[float], ys: Sequence[float]) -> list[int]:
    """Indices of points no other point beats (x no larger and y no smaller, one strictly),
    sorted by x: lower x (latency) and higher y (quality) are better."""
    pts = list(zip(xs, ys, strict=True))
    front = []
    for i, (xi, yi) in enumerate(pts):
        dominated = any(xj <= xi and yj >= yi and (xj < xi or yj > yi)
                        for j, (xj, yj) in enumerate(pts) if j != i)
        if not dominated:
            front.append(i)
    return sorted(front, key=lambda i: (pts[i][0], -pts[i][1]))


def _frontier_usable(rows: Sequence[dict[str, Any]]) -> list[dict[str, Any]]:
    """Runs with a mean score and a positive ms/decision, by architecture then speed."""
    usable = [r for r in rows if _finite(r["ms_per_decision"]) and r["ms_per_decision"] > 0
              and _finite(r["mean"])]
    order = {a: i for i, a in enumerate(_archs(usable))}
    return sorted(usable, key=lambda r: (order[r.get("arch")], r["ms_per_decision"]))


def _marker(row: dict[str, Any]) -> tuple[str, str]:
    """(marker, face colour): X unmasked, o masked, s no plan model; hollow for v1."""
    color = _color(row)
    if row.get("arch") is None:
        return "s", color
    marker = "X" if row.get("constraint") == "none" else "o"
    return marker, ("white" if row.get("arch") == PAPER_ARCH else color)


def _frontier_panel(ax, usable: Sequence[dict[str, Any]], key: str, lo: str, hi: str) -> None:
    ms = [r["ms_per_decision"] for r in usable]
    ys = [r[key] if _finite(r[key]) else 0.0 for r in usable]
    front = pareto_front(ms, ys)
    fx, fy = [ms[i] for i in front], [ys[i] for i in front]
    # the frontier as a step line under the points: each frontier run is best until a
    # faster one is no better
    ax.step(fx, fy, where="post", color=_FRONTIER_COLOR, lw=2.2, alpha=0.8, zorder=2)
    ax.plot(fx, fy, "o", ms=14, mfc="none", mec=_FRONTIER_COLOR, mew=1.5, zorder=2)
    for r, x, y in zip(usable, ms, ys, strict=True):
        marker, face = _marker(r)
        ax.errorbar([x], [y], yerr=np.array([_err(r, key, lo, hi)]).T, fmt=marker,
                    color=_color(r), mfc=face, capsize=3, markersize=7, zorder=3, lw=1)
    ax.set_xscale("log")
    _log_axis(ax.xaxis)
    ax.tick_params(axis="x", which="minor", labelsize=7)
    ax.set_xlabel("ms per decision (log scale)")
    ax.grid(alpha=0.3, which="both")
    if len(usable) > 1:
        span = max(ms) / min(ms)
        ax.set_xlim(min(ms) / span ** 0.12, max(ms) * span ** 0.12)
    else:
        ax.set_xlim(ms[0] / 2, ms[0] * 2)


def _frontier_key(ax, usable: Sequence[dict[str, Any]], on_front: set[int]) -> None:
    """The numbered runs as a small table (grouped by architecture), then the legend."""
    from matplotlib.lines import Line2D

    ax.axis("off")
    lines: list[tuple[str, str]] = []  # (text, colour)
    head = f"{'#':>2}  {'run':<26}{'mean':>7}{'cap %':>6}{'ms':>6}"
    arch = object()
    for i, r in enumerate(usable):
        if r.get("arch") != arch:
            arch = r.get("arch")
            lines.append((arch_name(arch), "black"))
        name = FM.display_name(r)
        name = name if len(name) <= 25 else name[:24] + "…"
        star = "*" if i in on_front else " "
        lines.append((f"{i + 1:>2}{star} {name:<26}{r['mean']:>7.1f}"
                      f"{r['pct_cap']:>6.0f}{r['ms_per_decision']:>6.3g}", _color(r)))
    ax.text(0.0, 1.0, head, transform=ax.transAxes, family="monospace", fontsize=6.5,
            va="top", fontweight="bold")
    step = min(0.045, 0.62 / max(1, len(lines)))
    for j, (text, color) in enumerate(lines):
        ax.text(0.0, 1.0 - (j + 1.3) * step, text, transform=ax.transAxes, va="top",
                family="monospace", fontsize=6.5, color=color,
                fontweight="bold" if color == "black" else "normal")
    reranks = sorted({r.get("rerank") or "" for r in usable})
    handles = [Line2D([], [], ls="-", lw=2.2, color=_FRONTIER_COLOR,
                      label="Pareto frontier (* in the key)")]
    handles += [Line2D([], [], ls="", marker="o", color=_RERANK_COLORS.get(rr, "#7f7f7f"),
                       label=f"rerank {rr}" if rr in _RERANK_COLORS else (rr or "other"))
                for rr in reranks]
    archs = _archs(usable)
    if PAPER_ARCH in archs:
        handles.append(Line2D([], [], ls="", marker="o", color="0.3", mfc="white",
                              label=f"hollow: {arch_name(PAPER_ARCH)}"))
    for other in (a for a in archs if a is not None and a != PAPER_ARCH):
        handles.append(Line2D([], [], ls="", marker="o", color="0.3",
                              label=f"filled: {arch_name(other)}"))
    if any(r.get("constraint") == "none" for r in usable):
        handles.append(Line2D([], [], ls="", marker="X", color="0.3", mfc="white",
                              label="X: --constraint none"))
    ax.legend(handles=handles, loc="lower left", fontsize=6.5, frameon=False,
              bbox_to_anchor=(0.0, 0.0), ncol=2)


def frontier_figure(rows: Sequence[dict[str, Any]]):
    """Mean score (log) and % of episodes at the cap against ms per decision (log), the
    Pareto frontier of each; numbered points, a key naming them."""
    usable = _frontier_usable(rows)
    fig = _blank_figure(15.0, 5.6)
    grid = fig.add_gridspec(1, 3, width_ratios=(1.0, 1.0, 0.92))
    ax_mean, ax_cap, ax_key = (fig.add_subplot(grid[0, i]) for i in range(3))
    ax_mean.set_title("Mean episode score (log scale)", fontsize=10)
    caps = sorted({r["cap"] for r in usable if r.get("cap") is not None})
    cap_text = "/".join(str(c) for c in caps) or "the"
    ax_cap.set_title(f"Episodes that reach the {cap_text}-placement cap (%)", fontsize=10)
    if not usable:
        for ax in (ax_mean, ax_cap):
            _no_data(ax, "decisions (any eval run)")
        ax_key.axis("off")
    else:
        _frontier_panel(ax_mean, usable, "mean", "ci_low", "ci_high")
        _score_axis(ax_mean, usable)
        _frontier_panel(ax_cap, usable, "pct_cap", "pct_cap_low", "pct_cap_high")
        ax_cap.set_ylim(-4, 108)
        numbers = [str(i + 1) for i in range(len(usable))]
        for ax, key in ((ax_mean, "mean"), (ax_cap, "pct_cap")):
            ys = [r[key] if _finite(r[key]) else 0.0 for r in usable]
            place_labels(ax, list(zip([r["ms_per_decision"] for r in usable], ys,
                                      strict=True)), numbers, fontsize=7)
        ms = [r["ms_per_decision"] for r in usable]
        on_front = set(pareto_front(ms, [r["mean"] for r in usable]))
        _frontier_key(ax_key, usable, on_front)
    fig.suptitle("Which settings buy the most score per millisecond of planning? "
                 "(error bars: 95% bootstrap CI over episodes)", fontsize=11)
    fig.tight_layout()
    return fig


def compute_frontier(rows: Sequence[dict[str, Any]], path: str | Path) -> Path:
    """Draw ``frontier_figure`` into ``path`` (a PNG); return the path."""
    return _save(frontier_figure(rows), path)


# ---------------------------------------------------------------------------- K scaling
def k_scaling_figure(rows: Sequence[dict[str, Any]]):
    """Mean score (bootstrap CI) and ms/decision against K for Mask + heuristic at H=8,
    one line per architecture."""
    fig, (ax_mean, ax_ms) = _new_figure(2, width=10.5, height=4.4)
    ax_mean.set_title("Mean episode score (log scale)", fontsize=10)
    ax_ms.set_title("ms per decision (log scale)", fontsize=10)
    series = []
    for arch in _archs(rows):
        if arch is None:
            continue
        ks = sorted({r["K"] for r in rows if r.get("arch") == arch and r.get("K")})
        picked = [p for p in (_pick(rows, arch, "mask", "heuristic", PAPER_H, k) for k in ks)
                  if p is not None]
        if len(picked) >= 2:
            series.append((arch, picked))
    if not series:
        _no_data(ax_mean, f"constraint mask, rerank heuristic, H={PAPER_H}\nat two K or more")
        _no_data(ax_ms, f"constraint mask, rerank heuristic, H={PAPER_H}\nat two K or more")
    every_k: set[int] = set()
    for arch, picked in series:
        ks = [r["K"] for r in picked]
        every_k |= set(ks)
        style = dict(mfc="white") if arch == PAPER_ARCH else {}
        name = arch_name(arch)
        errs = np.array([_err(r, "mean", "ci_low", "ci_high") for r in picked]).T
        line = "--" if arch == PAPER_ARCH else "-"
        ax_mean.errorbar(ks, [r["mean"] for r in picked], yerr=errs, fmt="o", ls=line,
                         capsize=4, color="#1f77b4", label=name, ms=7, **style)
        ax_ms.plot(ks, [r["ms_per_decision"] for r in picked], marker="s", ls=line,
                   color="#ff7f0e", label=name, ms=7, **style)
        for r in picked:
            ax_mean.annotate(f"{r['mean']:.3g}", (r["K"], r["mean"]), xytext=(6, 4),
                             textcoords="offset points", fontsize=7)
            ax_ms.annotate(f"{r['ms_per_decision']:.3g}", (r["K"], r["ms_per_decision"]),
                           xytext=(6, 4), textcoords="offset points", fontsize=7)
    if series:
        for ax in (ax_mean, ax_ms):
            ax.set_xscale("log", base=2)
            ax.set_xticks(sorted(every_k), [str(k) for k in sorted(every_k)])
            ax.minorticks_off()
            ax.set_xlabel("K (candidates per decision)")
            ax.grid(alpha=0.3)
            ax.legend(fontsize=8, loc="best")
        _score_axis(ax_mean, [r for _, p in series for r in p], headroom=2.0)
        for ax in (ax_mean, ax_ms):
            ax.set_xlim(min(every_k) / 1.25, max(every_k) * 1.3)
        ax_ms.set_yscale("log")
        _log_axis(ax_ms.yaxis)
        ax_ms.tick_params(axis="y", which="minor", labelsize=6)
        ax_ms.margins(y=0.15)
    fig.suptitle("Do more candidates (K) buy more score, and what do they cost? "
                 f"\nMask + heuristic at H={PAPER_H} (error bars: 95% bootstrap CI)",
                 fontsize=10)
    fig.tight_layout()
    return fig


def k_scaling(rows: Sequence[dict[str, Any]], path: str | Path) -> Path:
    """Draw ``k_scaling_figure`` into ``path`` (a PNG); return the path."""
    return _save(k_scaling_figure(rows), path)


def write_figures(registry: Registry, runs: Sequence[dict[str, Any]],
                  out_dir: str | Path) -> list[Path]:
    """Write the three PNGs into ``out_dir`` (created if missing), and the training curves
    when the registry holds training runs with metrics; return their paths."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    rows = figure_rows(registry, runs)
    paths = [
        masking_effect(rows, out / FIGURE_NAMES[0]),
        compute_frontier(rows, out / FIGURE_NAMES[1]),
        k_scaling(rows, out / FIGURE_NAMES[2]),
    ]
    curves = registry_curves(registry)
    if curves:
        paths.append(training_curves(curves, out / TRAINING_FIGURE))
    return paths


# ---------------------------------------------------------------------------- training curves
TRAINING_COMMANDS = {"train-denoiser": "denoiser", "train-dqn": "dqn"}
"""Training commands whose runs have curves, and the kind of checkpoint each makes."""
X_LABELS = {"denoiser": "epoch", "dqn": "transitions (placements, all training games)"}
ROW_TITLES = {
    "denoiser": "Plan models: does held-out loss fall and first-action accuracy rise?",
    "dqn": "DQN critic: does the TD loss settle, and do its training games last longer?",
}
CURVE_KEYS: dict[str, dict[str, tuple[str, str, str]]] = {
    "denoiser": {
        "train_loss": ("loss", "-", "train loss"),
        "val_loss": ("loss", "--", "held-out loss"),
        "val_first_nll": ("loss", ":", "held-out first-action NLL"),
        "val_first_accuracy": ("accuracy", "-", "top-1, masked"),
        "val_first_acc_masked": ("accuracy", "-", "top-1, masked"),
        "val_first_accuracy_unmasked": ("accuracy", ":", "top-1, unmasked"),
        "val_first_acc": ("accuracy", ":", "top-1, unmasked"),
        "val_first_top5": ("accuracy", "--", "top-5, masked"),
        "val_first_top10": ("accuracy", "-.", "top-10, masked"),
    },
    "dqn": {
        "loss": ("td", "-", "TD loss (Huber)"),
        "q_mean": ("q", "-", "mean Q(s, a) of the trained batches"),
        "episode_score": ("score", "-", "mean score"),
        "episode_length": ("length", "-", "mean placements"),
    },
}
"""key -> (panel, line style, legend text) of each kind's known metrics."""
PANEL_TITLES = {
    "loss": "Loss (lower is better)",
    "accuracy": "Held-out first-action accuracy",
    "td": "TD loss of the updates",
    "q": "Critic's value: mean Q(s, a)",
    "score": "Return: training games' mean score",
    "length": "Training games' mean length (placements)",
}
BOOKKEEPING = {"seconds", "epoch", "lr", "epsilon", "episodes", "updates", "transitions",
               "recent_score", "recent_length", "val_first_top1"}
"""Metrics not drawn: clocks, schedules, counters, and top-1 (the masked accuracy again)."""


@dataclass
class Curves:
    """One training run's metrics: ``series[key]`` is a list of (step, value)."""

    name: str
    kind: str
    series: dict[str, list[tuple[float, float]]] = field(default_factory=dict)
    sha256: str | None = None


def _shipped_names() -> dict[str, str]:
    """sha256 -> display name of every shipped checkpoint (from its sidecar)."""
    out = {}
    for table in (W.DENOISERS, W.CRITICS):
        for name, path in table.items():
            sidecar = _read_sidecar(path)
            if sidecar.get("sha256"):
                out[sidecar["sha256"]] = f"shipped {name} ({path.name})"
    return out


def _read_sidecar(path: Path) -> dict[str, Any]:
    try:
        data = json.loads(Path(path).with_suffix(".json").read_text())
    except (OSError, ValueError):
        return {}
    return data if isinstance(data, dict) else {}


def registry_curves(registry: Registry, run_ids: Sequence[str] = ()) -> list[Curves]:
    """The curves of training runs: ``run_ids`` (each must be a train-denoiser or
    train-dqn run), else every training run with metrics, oldest first. A run whose
    checkpoint has a shipped file's sha256 is named after it."""
    if run_ids:
        runs = []
        for rid in run_ids:
            run = registry.get_run(rid)
            if run is None:
                raise UserError(f"no training run with id {rid!r} in {registry.path}")
            if run["command"] not in TRAINING_COMMANDS:
                raise UserError(f"run {rid} is a {run['command']} run, not a training run "
                                f"({', '.join(TRAINING_COMMANDS)})")
            runs.append(run)
    else:
        runs = [r for r in registry.runs() if r["command"] in TRAINING_COMMANDS]
    shipped = _shipped_names()
    out = []
    for run in runs:
        curves = Curves(run["run_id"], TRAINING_COMMANDS[run["command"]])
        for m in registry.db.query("SELECT step, key, value FROM metrics WHERE run_id = ? "
                                   "ORDER BY step, rowid", [run["run_id"]]):
            curves.series.setdefault(m["key"], []).append((float(m["step"]), m["value"]))
        if not curves.series:
            if run_ids:
                raise UserError(f"training run {run['run_id']} has no metrics in "
                                f"{registry.path}")
            continue
        made = list(registry.db.query(
            "SELECT sha256, path FROM artifacts WHERE run_id = ? AND kind = ? ORDER BY rowid",
            [run["run_id"], curves.kind]))
        if made:
            curves.sha256 = made[-1]["sha256"]
            curves.name += f": {Path(made[-1]['path']).name} (sha256 {curves.sha256[:8]})"
        if curves.sha256 in shipped:
            curves.name = f"{shipped[curves.sha256]}: run {run['run_id']}"
        out.append(curves)
    return out


def shipped_curves(skip_sha256: Iterable[str | None] = ()) -> list[Curves]:
    """The shipped checkpoints' curves from their JSON sidecars: a denoiser's ``history``
    (one row per epoch), a critic's ``history`` where it has one, else its final
    ``metrics`` (one point). Checkpoints whose sha256 is in ``skip_sha256`` are left out
    (their run's full curves come from a registry)."""
    skip = set(skip_sha256)
    out = []
    for kind, table in (("denoiser", W.DENOISERS), ("dqn", W.CRITICS)):
        for name, path in table.items():
            sidecar = _read_sidecar(path)
            if not sidecar or sidecar.get("sha256") in skip:
                continue
            curves = Curves(f"shipped {name} ({path.name})", kind, sha256=sidecar.get("sha256"))
            history = sidecar.get("history")
            if not isinstance(history, list):
                final = sidecar.get("metrics")
                history = [final] if isinstance(final, dict) else []
                if history:
                    curves.name += ": final interval only"
            x_key = "epoch" if kind == "denoiser" else "transitions"
            for i, row in enumerate(history):
                x = float(row.get(x_key, i + 1))
                for key, value in row.items():
                    if key != x_key and isinstance(value, int | float):
                        curves.series.setdefault(key, []).append((x, float(value)))
            if curves.series:
                out.append(curves)
    return out


def _panels(kind: str, curves: Sequence[Curves]) -> list[str]:
    """The panels of one kind's row: the known ones that have data, then one per unknown
    metric (anything a newer trainer records is drawn, not dropped)."""
    known = CURVE_KEYS[kind]
    keys = {k for c in curves for k in c.series if k not in BOOKKEEPING}
    panels = list(dict.fromkeys(known[k][0] for k in known if k in keys))
    return panels + sorted(k for k in keys if k not in known)


def training_figure(curves: Sequence[Curves]):
    """One row of panels per kind of checkpoint (plan models, critic): one colour per run
    (the row's legend), one line style per metric (each panel's legend)."""
    import matplotlib
    from matplotlib.lines import Line2D
    from matplotlib.ticker import FuncFormatter, PercentFormatter

    kinds = [k for k in ("denoiser", "dqn") if any(c.kind == k for c in curves)]
    if not kinds:
        raise UserError("no training run with metrics to draw")
    rows = [(k, _panels(k, [c for c in curves if c.kind == k])) for k in kinds]
    fig = _blank_figure(15.0, 4.3 * len(rows) + 0.5)
    fig.set_layout_engine("constrained")
    subfigs = fig.subfigures(len(rows), 1) if len(rows) > 1 else [fig.subfigures(1, 1)]
    palette = matplotlib.colormaps["tab10"].colors
    colors = {id(c): palette[i % len(palette)] for i, c in enumerate(curves)}
    for sub, (kind, panels) in zip(subfigs, rows, strict=True):
        mine = [c for c in curves if c.kind == kind]
        known = CURVE_KEYS[kind]
        sub.suptitle(ROW_TITLES[kind], fontsize=10, fontweight="bold")
        axes = sub.subplots(1, len(panels), squeeze=False)[0]
        for ax, panel in zip(axes, panels, strict=True):
            styles: dict[str, str] = {}
            for c in mine:
                order = [k for k in known if k in c.series] + sorted(
                    k for k in c.series if k not in known)
                for key, pts in ((k, c.series[k]) for k in order):
                    where, style, text = known.get(key, (key, "-", key))
                    if where != panel or key in BOOKKEEPING:
                        continue
                    styles.setdefault(text, style)
                    xs, ys = zip(*pts, strict=True)
                    ax.plot(xs, ys, ls=style, color=colors[id(c)], lw=1.4,
                            marker="o" if len(pts) <= 30 else None, ms=3.5)
            ax.set_title(PANEL_TITLES.get(panel, panel), fontsize=9)
            ax.set_xlabel(X_LABELS[kind], fontsize=8)
            ax.tick_params(labelsize=7)
            ax.grid(alpha=0.3)
            if all(len(c.series.get(k, ())) <= 1 for c in mine for k in c.series):
                ax.set_xlim(left=0)  # a final value alone: where it lies in training
            if kind == "dqn":
                ax.xaxis.set_major_formatter(FuncFormatter(
                    lambda v, _: f"{v / 1000:g}k" if v else "0"))
            if panel == "accuracy":
                ax.yaxis.set_major_formatter(PercentFormatter(1.0, decimals=0))
            if len(styles) > 1:
                ax.legend(handles=[Line2D([], [], ls=st, color="0.35", label=text)
                                   for text, st in styles.items()], fontsize=7, loc="best")
        sub.legend(handles=[Line2D([], [], color=colors[id(c)], marker="o", ms=4,
                                   label=c.name) for c in mine],
                   loc="outside lower center", ncol=min(3, len(mine)), fontsize=7.5,
                   frameon=False)
    fig.suptitle("Did training converge? Learning curves of the plan models and the critic",
                 fontsize=11)
    return fig


def training_curves(curves: Sequence[Curves], path: str | Path) -> Path:
    """Draw ``training_figure`` into ``path`` (a PNG); return the path."""
    return _save(training_figure(curves), path)


def write_training_curves(path: str | Path, registry: Registry | None = None,
                          run_ids: Sequence[str] = (), shipped: bool = False) -> Path:
    """``report --training-curves``: the registry's training runs (``run_ids``, else all
    with metrics) and, with ``shipped``, the shipped checkpoints' sidecars (a registry run
    of a shipped checkpoint replaces its sidecar)."""
    curves = registry_curves(registry, run_ids) if registry is not None else []
    if shipped:
        curves = curves + shipped_curves(c.sha256 for c in curves)
    if not curves:
        where = f" in {registry.path}" if registry is not None else ""
        raise UserError(f"no training run with metrics{where}; train with `difftetris "
                        "train-denoiser` or `train-dqn`, or add --shipped")
    return training_curves(curves, path)


# ---------------------------------------------------------------------------- episode GIF
def episode_gif(decisions: Sequence[dict[str, Any]], path: str | Path, fps: float = GIF_FPS,
                title: str = "", start_score: int = 0) -> int:
    """Animate recorded decisions (``decisions`` rows, step order) as a GIF at ``path``.

    Each frame is the board before the decision with the executed placement
    highlighted (simulated with the engine); ``start_score`` is the score before the
    first one. Returns the number of frames.
    """
    from matplotlib.animation import PillowWriter
    from matplotlib.colors import ListedColormap

    from ..game import engine as T

    cmap = ListedColormap(["#f4f4f4", "#6b6b6b", "#f2b705", "#d62728"])  # empty/filled/new/bad
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(2.6, 4.6), dpi=80)
    FigureCanvasAgg(fig)
    ax = fig.add_axes((0.05, 0.02, 0.9, 0.82))
    image = ax.imshow(np.zeros((T.ROWS, T.COLS)), cmap=cmap, vmin=0, vmax=3,
                      interpolation="nearest")
    ax.set_xticks(np.arange(-0.5, T.COLS), minor=True)
    ax.set_yticks(np.arange(-0.5, T.ROWS), minor=True)
    ax.grid(which="minor", color="white", lw=0.5)
    ax.tick_params(which="both", length=0, labelbottom=False, labelleft=False)
    caption = fig.text(0.5, 0.985, "", ha="center", va="top", fontsize=7)
    writer = PillowWriter(fps=fps)
    score = start_score
    with writer.saving(fig, str(path), dpi=80):
        for d in decisions:
            board = T.unpack_board_bytes(d["board"])
            piece, action = int(d["piece"]), int(d["action"])
            sim = EN.placement(board, piece, action)
            frame = board.astype(np.int64)
            if sim["feasible"]:
                frame[sim["cells"]] = 2
            else:
                frame[0, :] = np.where(frame[0, :] == 1, 1, 3)
            image.set_data(frame)
            what = EN.action_text(action) if sim["feasible"] else "infeasible"
            caption.set_text(f"{title}\nep {d['episode']} step {d['step']}  score {score}\n"
                             f"{T.PIECE_NAMES[piece]} -> {what}  next "
                             f"{T.PIECE_NAMES[int(d['next_piece'])]}  regret {d['regret']:.2f}")
            writer.grab_frame()
            score += int(d["points"])
    return len(decisions)
