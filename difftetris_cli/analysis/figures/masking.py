"""``masking_effect.png``: does the feasibility mask help, and does reranking by the DQN
critic hurt? Mean score of No mask + heuristic, Mask + heuristic and Mask + DQN at H=8,
one panel per plan-model architecture (each on its own scale).
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from .common import (
    PAPER_H,
    ReportFigure,
    arch_name,
    archs_of,
    err_bar,
    new_figure,
    no_data,
    pick,
    rerank_color,
    save,
)

MASKING_FIGURE = "masking_effect.png"
MASKING_ROLES = (("none", "heuristic", "No mask\n+ heuristic"),
                 ("mask", "heuristic", "Mask\n+ heuristic"),
                 ("mask", "dqn", "Mask\n+ DQN critic"))
"""(constraint, rerank, tick text) of the masking figure's bars, all at ``PAPER_H``."""


def masking_figure(rows: Sequence[dict[str, Any]]):
    """Bars of mean score (bootstrap CI) per masking configuration, one panel per
    architecture; each bar's tick also gives its share of episodes at the cap."""
    archs = [a for a in archs_of(rows) if a is not None
             and any(pick(rows, a, c, rr, PAPER_H) for c, rr, _ in MASKING_ROLES)]
    fig, axes = new_figure(max(1, len(archs)), width=5.2 * max(1, len(archs)) + 0.6,
                           height=4.4)
    if not archs:
        no_data(axes[0], "a diffusion planner at H=8 (constraint none or mask,\n"
                         "rerank heuristic or dqn)")
    for ax, arch in zip(axes, archs, strict=False):
        picked = [(text, pick(rows, arch, c, rr, PAPER_H)) for c, rr, text in MASKING_ROLES]
        x = np.arange(len(picked))
        values = [r["mean"] if r else 0.0 for _, r in picked]
        errs = np.array([err_bar(r, "mean", "ci_low", "ci_high") if r else (0.0, 0.0)
                         for _, r in picked]).T
        ax.bar(x, values, yerr=errs, capsize=5, alpha=0.85, edgecolor="black", linewidth=0.6,
               color=[rerank_color(r) if r else "white" for _, r in picked],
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
    return save(masking_figure(rows), path)



FIGURE = ReportFigure(MASKING_FIGURE, lambda registry, runs, rows, path: masking_effect(rows, path))
