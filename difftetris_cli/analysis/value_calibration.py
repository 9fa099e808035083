"""Is the learned value right about the future? Its calibration on held-out games.

``calibration(pred, realised, stack, left)`` gives the numbers, ``calibration_figure``
draws them in three panels a person reads at a glance: predicted against realised return
(binned means, the diagonal), the error by stack height, and the error by placements
left before the game ended (games that reached the cap in a bin of their own).
"""

from __future__ import annotations

from typing import Any

import numpy as np

LEFT_BINS = ((1, 5), (6, 10), (11, 20), (21, 40), (41, 100), (101, 10**9))
"""Placements left before a death, binned (the last bin: far from any death)."""


def _stats(err: np.ndarray) -> dict[str, float]:
    if err.size == 0:
        return {"n": 0, "bias": float("nan"), "rmse": float("nan")}
    return {"n": int(err.size), "bias": float(err.mean()),
            "rmse": float(np.sqrt((err ** 2).mean()))}


def calibration(pred: np.ndarray, realised: np.ndarray, stack: np.ndarray,
                left: np.ndarray) -> dict[str, Any]:
    """The figure's numbers: overall RMSE, bias, R^2 and the correlation; per stack
    height (0-3, 4-7, ... rows) and per placements-left bin: n, bias, RMSE."""
    pred, realised = np.asarray(pred, float), np.asarray(realised, float)
    err = pred - realised
    var = realised.var()
    out: dict[str, Any] = _stats(err) | {
        "r2": float(1 - (err ** 2).mean() / var) if var > 0 else float("nan"),
        "corr": float(np.corrcoef(pred, realised)[0, 1]) if pred.size > 1 else float("nan"),
        "realised_mean": float(realised.mean()) if realised.size else float("nan"),
        "realised_std": float(realised.std()) if realised.size else float("nan")}
    out["by_stack"] = {}
    for lo in range(0, 20, 4):
        sel = (stack >= lo) & (stack < lo + 4)
        out["by_stack"][f"{lo}-{lo + 3}"] = _stats(err[sel])
    out["by_left"] = {}
    for lo, hi in LEFT_BINS:
        sel = (left >= lo) & (left <= hi)
        name = f"{lo}-{hi}" if hi < 10**9 else f">{lo - 1}"
        out["by_left"][name] = _stats(err[sel])
    out["by_left"]["reached cap"] = _stats(err[left < 0])
    return out


def calibration_figure(pred: np.ndarray, realised: np.ndarray, stack: np.ndarray,
                       left: np.ndarray, path: str, title: str) -> dict[str, Any]:
    """Draw the three panels to ``path`` (PNG); return ``calibration``'s numbers."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    stats = calibration(pred, realised, stack, left)
    fig, axes = plt.subplots(1, 3, figsize=(15, 4.6))
    ax = axes[0]
    lo, hi = float(min(pred.min(), realised.min())), float(max(pred.max(), realised.max()))
    ax.hexbin(pred, realised, gridsize=40, cmap="Blues", mincnt=1, bins="log")
    edges = np.quantile(pred, np.linspace(0, 1, 16))
    which = np.clip(np.searchsorted(edges, pred, side="right") - 1, 0, 14)
    bx = [pred[which == i].mean() for i in range(15) if (which == i).any()]
    by = [realised[which == i].mean() for i in range(15) if (which == i).any()]
    ax.plot(bx, by, "o-", color="tab:orange", label="realised mean per predicted bin")
    ax.plot([lo, hi], [lo, hi], "k--", lw=1, label="predicted = realised")
    ax.set_xlabel("predicted return V (points)")
    ax.set_ylabel("realised return (points)")
    ax.set_title(f"held-out: RMSE {stats['rmse']:.1f}, bias {stats['bias']:+.1f}, "
                 f"R² {stats['r2']:.2f}")
    ax.legend(loc="upper left", fontsize=8)
    for ax, key, xlabel in ((axes[1], "by_stack", "stack height outside the well (rows)"),
                            (axes[2], "by_left", "placements left before the game ended")):
        names = [k for k, v in stats[key].items() if v["n"] > 0]
        x = np.arange(len(names))
        ax.bar(x - 0.2, [stats[key][k]["rmse"] for k in names], 0.4, label="RMSE")
        ax.bar(x + 0.2, [stats[key][k]["bias"] for k in names], 0.4, label="bias (pred - real)")
        for i, k in enumerate(names):  # the counts along the top, inside the panel
            ax.text(i, 0.97, f"n={stats[key][k]['n']}", transform=ax.get_xaxis_transform(),
                    ha="center", va="top", fontsize=7, color="0.35")
        ax.axhline(0, color="k", lw=0.8)
        ax.set_xticks(x, names, rotation=20 if key == "by_left" else 0, fontsize=8)
        ax.set_xlabel(xlabel)
        ax.margins(y=0.15)
        ax.set_ylabel("points")
        ax.legend(fontsize=8, loc="center right")
    axes[1].set_title("error by stack height")
    axes[2].set_title("error by placements left before a death")
    fig.suptitle(title, fontsize=11)
    fig.tight_layout()
    fig.savefig(path, dpi=110, metadata={"Software": None})
    plt.close(fig)
    return stats
