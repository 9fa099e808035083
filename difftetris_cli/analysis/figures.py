"""The paper's three figures, drawn from the registry with matplotlib (Agg, no display).

* ``masking_effect.png``: mean score and % of episodes > 0 for No Mask + Heur,
  Mask + Heur and Mask + DQN (H=8) (paper Fig. "masking").
* ``compute_frontier.png``: mean score and % > 0 against ms per decision (log x)
  for every reported run, Pareto frontier (faster and better) dashed.
* ``k_scaling.png``: mean score and ms per decision against K for the
  Mask + Heur rows with K = 16, 32, 64.

Error bars are the report's 95% percentile-bootstrap CIs (of the mean score, and of
the share of episodes > 0, over episodes). Labels missing from the registry are
left out; a figure with none of its labels says so in the picture.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from ..game import engine as EN
from ..runs.registry import Registry
from . import formats as FM
from . import statistics as ST
from . import table as TB

MASKING_LABELS = ("No Mask + Heur", "Mask + Heur", "Mask + DQN (H=8)")
K_SCALING_LABELS = ("Mask + Heur (K=16)", "Mask + Heur (K=32)", "Mask + Heur")
FIGURE_NAMES = ("masking_effect.png", "compute_frontier.png", "k_scaling.png")
DPI = 120
GIF_FPS = 4.0
"""Frames per second of ``show --gif``."""
GIF_MAX_FRAMES = 300
"""Decisions ``show --gif`` animates at most (a 2000-step episode would be a huge file)."""

_RERANK_COLORS = {"heuristic": "#1f77b4", "dqn": "#d62728", "hybrid": "#9467bd",
                  "eltetris": "#ff7f0e", "mpc": "#8c564b"}


def figure_rows(registry: Registry, runs: Sequence[dict[str, Any]]) -> list[dict[str, Any]]:
    """Table rows plus ``pct_ci_low`` / ``pct_ci_high`` (bootstrap CI of % > 0)."""
    rows = []
    for run in runs:
        row = TB.run_row(registry, run)
        scores = TB.episodes_frame(registry, run["run_id"])["score"].to_numpy(dtype=np.float64)
        row["pct_ci_low"], row["pct_ci_high"] = ST.bootstrap_ci(100.0 * (scores > 0))
        row["arch"] = run_arch(run)
        rows.append(row)
    return rows


def run_arch(run: dict[str, Any]) -> str:
    """``v2`` for a run of the v2 denoiser (by its config's name or its label), else ``v1``."""
    import json

    try:
        cfg = json.loads(run.get("config") or "{}")
    except ValueError:
        cfg = {}
    if cfg.get("denoiser") == "v2" or (run.get("label") or "").startswith("v2"):
        return "v2"
    return "v1"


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
            box = ann.get_window_extent(renderer).expanded(1.05, 1.15)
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
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(width, height), dpi=DPI)
    FigureCanvasAgg(fig)
    axes = [fig.add_subplot(1, ncols, i + 1) for i in range(ncols)]
    return fig, axes


def _err(row: dict[str, Any], value: str, low: str, high: str) -> tuple[float, float]:
    v, lo, hi = row[value], row[low], row[high]
    if any(x is None or not math.isfinite(x) for x in (v, lo, hi)):
        return 0.0, 0.0
    return max(0.0, v - lo), max(0.0, hi - v)


def _no_data(ax, labels: Sequence[str]) -> None:
    ax.text(0.5, 0.5, "no run in the registry labelled\n" + "\n".join(labels),
            ha="center", va="center", transform=ax.transAxes, fontsize=9, color="0.4")
    ax.set_xticks([])
    ax.set_yticks([])


def _minor_tick(value: float, _pos: int) -> str:
    """Label the 2x and 5x minor ticks of a log axis (the others stay unlabelled)."""
    lead = value / 10 ** math.floor(math.log10(value) + 1e-9)
    return f"{value:g}" if round(lead) in (2, 5) else ""


def _by_label(rows: Sequence[dict[str, Any]], labels: Sequence[str]) -> list[dict[str, Any]]:
    """The first row of each label, in the order of ``labels`` (missing ones skipped)."""
    out = []
    for label in labels:
        match = [r for r in rows if r["label"] == label]
        if match:
            out.append(match[0])
    return out


def _color(row: dict[str, Any]) -> str:
    return _RERANK_COLORS.get(row.get("rerank") or "", "#7f7f7f")


def masking_effect(rows: Sequence[dict[str, Any]], path: Path) -> Path:
    """Bars of mean score and % > 0 for the masking labels, with bootstrap CIs."""
    picked = _by_label(rows, MASKING_LABELS)
    fig, (ax_mean, ax_pct) = _new_figure(2)
    panels = ((ax_mean, "mean", "ci_low", "ci_high", "Mean episode score"),
              (ax_pct, "pct_pos", "pct_ci_low", "pct_ci_high", "Episodes with score > 0 (%)"))
    for ax, key, lo, hi, title in panels:
        if not picked:
            _no_data(ax, MASKING_LABELS)
            ax.set_title(title)
            continue
        x = np.arange(len(picked))
        values = [r[key] if r[key] is not None and math.isfinite(r[key]) else 0.0
                  for r in picked]
        errs = np.array([_err(r, key, lo, hi) for r in picked]).T
        ax.bar(x, values, yerr=errs, capsize=5, color=[_color(r) for r in picked],
               alpha=0.85, edgecolor="black", linewidth=0.6)
        ticks = [f"{r['label']}\n" + (f"{v:.2f}" if key == "mean" else f"{v:.0f}%")
                 for r, v in zip(picked, values, strict=True)]
        ax.set_xticks(x, ticks, fontsize=8)
        ax.set_title(title)
        ax.set_ylim(bottom=0)
        ax.grid(axis="y", alpha=0.3)
    fig.suptitle("Effect of feasibility masking and reranking (error bars: 95% bootstrap CI)",
                 fontsize=10)
    fig.tight_layout()
    fig.savefig(path)
    return path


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


def compute_frontier(rows: Sequence[dict[str, Any]], path: Path) -> Path:
    """Mean score and % > 0 against ms/decision (log x), Pareto frontier dashed."""
    usable = [r for r in rows
              if r["ms_per_decision"] is not None and math.isfinite(r["ms_per_decision"])
              and r["ms_per_decision"] > 0 and r["mean"] is not None
              and math.isfinite(r["mean"])]
    fig, (ax_mean, ax_pct) = _new_figure(2, width=11.0, height=4.6)
    panels = ((ax_mean, "mean", "ci_low", "ci_high", "Mean episode score"),
              (ax_pct, "pct_pos", "pct_ci_low", "pct_ci_high", "Episodes with score > 0 (%)"))
    for ax, key, lo, hi, title in panels:
        ax.set_title(title + " vs. latency")
        if not usable:
            _no_data(ax, ["(any eval run with decisions)"])
            continue
        ms = [r["ms_per_decision"] for r in usable]
        ys = [r[key] for r in usable]
        front = pareto_front(ms, ys)
        # the frontier as a step line under the points: each frontier run is best until
        # a faster one is no better
        fx = [ms[i] for i in front]
        fy = [ys[i] for i in front]
        ax.step(fx, fy, where="post", color="#2ca02c", lw=2.2, alpha=0.8, zorder=2)
        ax.plot(fx, fy, "o", ms=13, mfc="none", mec="#2ca02c", mew=1.5, zorder=2)
        for r, x, y in zip(usable, ms, ys, strict=True):
            marker = "x" if r.get("constraint") == "none" else "o"
            hollow = r.get("arch", "v1") == "v1" and marker == "o"
            ax.errorbar([x], [y], yerr=np.array([_err(r, key, lo, hi)]).T, fmt=marker,
                        color=_color(r), capsize=4, markersize=7, zorder=3,
                        mfc="white" if hollow else _color(r))
        ax.set_xscale("log")
        from matplotlib.ticker import FuncFormatter

        ax.xaxis.set_major_formatter(FuncFormatter(lambda v, _: f"{v:g}"))
        ax.xaxis.set_minor_formatter(FuncFormatter(_minor_tick))
        ax.tick_params(axis="x", which="minor", labelsize=7)
        ax.set_xlabel("ms per decision (log scale)")
        ax.grid(alpha=0.3, which="both")
        if len(usable) > 1:
            span = max(ms) / min(ms)
            ax.set_xlim(min(ms) / span ** 0.15, max(ms) * span ** 0.15)
        lo_y, hi_y = ax.get_ylim()
        ax.set_ylim(lo_y, hi_y + 0.12 * (hi_y - lo_y))  # headroom for labels at the top
        place_labels(ax, list(zip(ms, ys, strict=True)), [FM.display_name(r) for r in usable])
        reranks = sorted({r.get("rerank") or "" for r in usable})
        from matplotlib.lines import Line2D

        handles = [Line2D([], [], ls="-", lw=2.2, color="#2ca02c", label="Pareto frontier")]
        handles += [Line2D([], [], ls="", marker="o", color=_RERANK_COLORS.get(rr, "#7f7f7f"),
                           label=rr or "other") for rr in reranks]
        archs = sorted({r.get("arch", "v1") for r in usable})
        if len(archs) > 1:
            handles += [Line2D([], [], ls="", marker="o", color="0.4", mfc="white",
                               label="v1 (hollow)"),
                        Line2D([], [], ls="", marker="o", color="0.4", label="v2 (filled)")]
        ax.legend(handles=handles, loc="best", fontsize=7)
    fig.suptitle("Compute-quality frontier (marker x: --constraint none, o: mask; "
                 "error bars: 95% bootstrap CI)", fontsize=10)
    fig.tight_layout()
    fig.savefig(path)
    return path


def k_scaling(rows: Sequence[dict[str, Any]], path: Path) -> Path:
    """Mean score (bootstrap CI) and ms/decision against K for the Mask + Heur rows."""
    picked = sorted((r for r in _by_label(rows, K_SCALING_LABELS) if r["K"] is not None),
                    key=lambda r: r["K"])
    fig, (ax_mean, ax_ms) = _new_figure(2)
    ax_mean.set_title("Mean episode score vs. K")
    ax_ms.set_title("ms per decision vs. K")
    if not picked:
        _no_data(ax_mean, K_SCALING_LABELS)
        _no_data(ax_ms, K_SCALING_LABELS)
    else:
        ks = [r["K"] for r in picked]
        means = [r["mean"] for r in picked]
        errs = np.array([_err(r, "mean", "ci_low", "ci_high") for r in picked]).T
        ax_mean.errorbar(ks, means, yerr=errs, fmt="o-", capsize=5, color="#1f77b4")
        for k, m, r in zip(ks, means, picked, strict=True):
            ax_mean.annotate(f"{m:.2f}\n(lat-norm {FM.fmt_number(r['lat_norm'], 3)})", (k, m),
                             xytext=(6, -4), textcoords="offset points", fontsize=7)
        ax_ms.plot(ks, [r["ms_per_decision"] for r in picked], "s-", color="#ff7f0e")
        for ax in (ax_mean, ax_ms):
            ax.set_xscale("log", base=2)
            ax.set_xticks(ks, [str(k) for k in ks])
            ax.minorticks_off()
            ax.set_xlabel("K (candidates per decision)")
            ax.grid(alpha=0.3)
        ax_ms.set_ylim(bottom=0)
    fig.suptitle("Compute scaling, Mask + Heur at H=8 (error bars: 95% bootstrap CI)",
                 fontsize=10)
    fig.tight_layout()
    fig.savefig(path)
    return path


def write_figures(registry: Registry, runs: Sequence[dict[str, Any]],
                  out_dir: str | Path) -> list[Path]:
    """Write the three PNGs into ``out_dir`` (created if missing); return their paths."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    rows = figure_rows(registry, runs)
    return [
        masking_effect(rows, out / FIGURE_NAMES[0]),
        compute_frontier(rows, out / FIGURE_NAMES[1]),
        k_scaling(rows, out / FIGURE_NAMES[2]),
    ]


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
