"""``k_scaling.png``: do more candidates (K) buy more score, and what do they cost? Mean
score and ms per decision against K for Mask + heuristic at H=8, one line per
architecture.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from .common import (
    PAPER_ARCH,
    PAPER_H,
    ReportFigure,
    arch_name,
    archs_of,
    err_bar,
    log_axis,
    new_figure,
    no_data,
    pick,
    save,
    score_axis,
)

K_SCALING_FIGURE = "k_scaling.png"


def k_scaling_figure(rows: Sequence[dict[str, Any]]):
    """Mean score (bootstrap CI) and ms/decision against K for Mask + heuristic at H=8,
    one line per architecture."""
    fig, (ax_mean, ax_ms) = new_figure(2, width=10.5, height=4.4)
    ax_mean.set_title("Mean episode score (log scale)", fontsize=10)
    ax_ms.set_title("ms per decision (log scale)", fontsize=10)
    series = []
    for arch in archs_of(rows):
        if arch is None:
            continue
        ks = sorted({r["K"] for r in rows if r.get("arch") == arch and r.get("K")})
        picked = [p for p in (pick(rows, arch, "mask", "heuristic", PAPER_H, k) for k in ks)
                  if p is not None]
        if len(picked) >= 2:
            series.append((arch, picked))
    if not series:
        no_data(ax_mean, f"constraint mask, rerank heuristic, H={PAPER_H}\nat two K or more")
        no_data(ax_ms, f"constraint mask, rerank heuristic, H={PAPER_H}\nat two K or more")
    every_k: set[int] = set()
    for arch, picked in series:
        ks = [r["K"] for r in picked]
        every_k |= set(ks)
        style = dict(mfc="white") if arch == PAPER_ARCH else {}
        name = arch_name(arch)
        errs = np.array([err_bar(r, "mean", "ci_low", "ci_high") for r in picked]).T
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
        score_axis(ax_mean, [r for _, p in series for r in p], headroom=2.0)
        for ax in (ax_mean, ax_ms):
            ax.set_xlim(min(every_k) / 1.25, max(every_k) * 1.3)
        ax_ms.set_yscale("log")
        log_axis(ax_ms.yaxis)
        ax_ms.tick_params(axis="y", which="minor", labelsize=6)
        ax_ms.margins(y=0.15)
    fig.suptitle("Do more candidates (K) buy more score, and what do they cost? "
                 f"\nMask + heuristic at H={PAPER_H} (error bars: 95% bootstrap CI)",
                 fontsize=10)
    fig.tight_layout()
    return fig


def k_scaling(rows: Sequence[dict[str, Any]], path: str | Path) -> Path:
    """Draw ``k_scaling_figure`` into ``path`` (a PNG); return the path."""
    return save(k_scaling_figure(rows), path)



FIGURE = ReportFigure(K_SCALING_FIGURE, lambda registry, runs, rows, path: k_scaling(rows, path))
