"""``compute_frontier.png``: which settings buy the most score per millisecond? Mean score
(log scale, so v1's tens and v2's thousands share one axis) and the share of episodes
that reach the placement cap against ms per decision (log), every reported run, the
Pareto frontier (faster and better) drawn as a step line. Points carry numbers
(``place_labels``); a key beside the panels names each run.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from .. import formats as FM
from .common import (
    PAPER_ARCH,
    RERANK_COLORS,
    ReportFigure,
    arch_name,
    archs_of,
    blank_figure,
    err_bar,
    finite,
    log_axis,
    no_data,
    rerank_color,
    save,
    score_axis,
)

FRONTIER_FIGURE = "compute_frontier.png"
_FRONTIER_COLOR = "#2ca02c"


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
    usable = [r for r in rows if finite(r["ms_per_decision"]) and r["ms_per_decision"] > 0
              and finite(r["mean"])]
    order = {a: i for i, a in enumerate(archs_of(usable))}
    return sorted(usable, key=lambda r: (order[r.get("arch")], r["ms_per_decision"]))


def _marker(row: dict[str, Any]) -> tuple[str, str]:
    """(marker, face colour): X unmasked, o masked, s no plan model; hollow for v1."""
    color = rerank_color(row)
    if row.get("arch") is None:
        return "s", color
    marker = "X" if row.get("constraint") == "none" else "o"
    return marker, ("white" if row.get("arch") == PAPER_ARCH else color)


def _frontier_panel(ax, usable: Sequence[dict[str, Any]], key: str, lo: str, hi: str) -> None:
    ms = [r["ms_per_decision"] for r in usable]
    ys = [r[key] if finite(r[key]) else 0.0 for r in usable]
    front = pareto_front(ms, ys)
    fx, fy = [ms[i] for i in front], [ys[i] for i in front]
    # the frontier as a step line under the points: each frontier run is best until a
    # faster one is no better
    ax.step(fx, fy, where="post", color=_FRONTIER_COLOR, lw=2.2, alpha=0.8, zorder=2)
    ax.plot(fx, fy, "o", ms=14, mfc="none", mec=_FRONTIER_COLOR, mew=1.5, zorder=2)
    for r, x, y in zip(usable, ms, ys, strict=True):
        marker, face = _marker(r)
        ax.errorbar([x], [y], yerr=np.array([err_bar(r, key, lo, hi)]).T, fmt=marker,
                    color=rerank_color(r), mfc=face, capsize=3, markersize=7, zorder=3, lw=1)
    ax.set_xscale("log")
    log_axis(ax.xaxis)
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
                      f"{r['pct_cap']:>6.0f}{r['ms_per_decision']:>6.3g}", rerank_color(r)))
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
    handles += [Line2D([], [], ls="", marker="o", color=RERANK_COLORS.get(rr, "#7f7f7f"),
                       label=f"rerank {rr}" if rr in RERANK_COLORS else (rr or "other"))
                for rr in reranks]
    archs = archs_of(usable)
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
    fig = blank_figure(15.0, 5.6)
    grid = fig.add_gridspec(1, 3, width_ratios=(1.0, 1.0, 0.92))
    ax_mean, ax_cap, ax_key = (fig.add_subplot(grid[0, i]) for i in range(3))
    ax_mean.set_title("Mean episode score (log scale)", fontsize=10)
    caps = sorted({r["cap"] for r in usable if r.get("cap") is not None})
    cap_text = "/".join(str(c) for c in caps) or "the"
    ax_cap.set_title(f"Episodes that reach the {cap_text}-placement cap (%)", fontsize=10)
    if not usable:
        for ax in (ax_mean, ax_cap):
            no_data(ax, "decisions (any eval run)")
        ax_key.axis("off")
    else:
        _frontier_panel(ax_mean, usable, "mean", "ci_low", "ci_high")
        score_axis(ax_mean, usable)
        _frontier_panel(ax_cap, usable, "pct_cap", "pct_cap_low", "pct_cap_high")
        ax_cap.set_ylim(-4, 108)
        numbers = [str(i + 1) for i in range(len(usable))]
        for ax, key in ((ax_mean, "mean"), (ax_cap, "pct_cap")):
            ys = [r[key] if finite(r[key]) else 0.0 for r in usable]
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
    return save(frontier_figure(rows), path)



FIGURE = ReportFigure(FRONTIER_FIGURE,
                      lambda registry, runs, rows, path: compute_frontier(rows, path))
