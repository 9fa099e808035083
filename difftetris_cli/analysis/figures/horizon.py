"""``score_horizon.png``, for planners that play for the score (DESIGN §11): does a longer
horizon buy points, and how many of the lines come in tetrises?

``horizon_figure`` draws, for every series of diffusion runs that differ only in H (the
same checkpoint, rerank, futures, tail, K, seed and cap, and the same critic and discount
where a critic reranks), the mean episode score against H
with its 95% bootstrap CI, and beside it the share of lines cleared by tetrises; expert
runs (the teachers) are drawn as horizontal reference lines. Runs are grouped by their
stored configs, never by their labels.
"""

from __future__ import annotations

from collections import defaultdict
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from ...runs.registry import Registry
from .common import (
    ReportFigure,
    arch_name,
    blank_figure,
    figure_rows,
    mean_score_axis,
    needs_log_scale,
    run_arch,
    run_config,
    save,
)

HORIZON_FIGURE = "score_horizon.png"
SERIES_KEYS = ("denoiser", "rerank", "futures", "tail", "K", "constraint", "seed", "max_steps",
               "dqn_sha256", "gamma", "value_sha256", "teacher_sha256")
"""What a series of runs shares (everything but H): a critic rerank's critic, a value
rerank's value model and the ``tetris`` evaluation's weights included."""


def _weights_name(cfg: dict[str, Any]) -> str:
    """``, weights NAME`` for a run played by ``--tetris-weights`` (a shipped name or the
    file's stem), else nothing."""
    given = cfg.get("tetris_weights")
    return f", weights {Path(str(given)).stem}" if given else ""


def _series_name(cfg: dict[str, Any], arch: str | None) -> str:
    futures = cfg.get("futures", 1)
    extra = f", M={futures}" if futures and futures != 1 else ""
    if cfg.get("dqn_sha256"):  # a critic took part: name it
        extra += f", critic {cfg.get('dqn')}"
    if cfg.get("value_sha256"):  # a learned value took part: name it by file and digest
        extra += f", V {Path(str(cfg.get('value'))).stem} ({cfg['value_sha256'][:8]})"
    return (f"{cfg.get('denoiser')} ({arch or arch_name(arch)}), {cfg.get('rerank')},"
            f" tail {cfg.get('tail')}, K={cfg.get('K')}{extra}{_weights_name(cfg)}")


def horizon_series(registry: Registry, runs: Sequence[dict[str, Any]],
                   rows: Sequence[dict[str, Any]] | None = None
                   ) -> tuple[dict[str, list[dict[str, Any]]], list[dict[str, Any]]]:
    """``(series name -> rows sorted by H, teacher rows)``; a series needs two horizons.
    ``rows`` are the runs' ``figure_rows`` when the caller has them (copied, not changed)."""
    rows = [dict(r) for r in rows] if rows is not None else figure_rows(registry, runs)
    groups: dict[tuple, list[dict[str, Any]]] = defaultdict(list)
    names: dict[tuple, str] = {}
    teachers = []
    for run, row in zip(runs, rows, strict=True):
        cfg = run_config(run)
        row["H"] = cfg.get("H")
        if cfg.get("planner") == "expert":
            row["name"] = (f"expert ({cfg.get('expert_eval')}{_weights_name(cfg)}), seed "
                           f"{cfg.get('seed')}, {row.get('episodes')} episodes")
            teachers.append(row)
            continue
        if cfg.get("planner", "diffusion") != "diffusion" or row["H"] is None:
            continue
        key = tuple(cfg.get(k) for k in SERIES_KEYS)
        groups[key].append(row)
        if key not in names:
            name = _series_name(cfg, run_arch(run))
            taken = set(names.values())
            if name in taken:  # same checkpoint and options, another seed or cap
                name += f", seed {cfg.get('seed')}, cap {cfg.get('max_steps')}"
            names[key] = name
    series = {}
    for key, members in groups.items():
        by_h = {}
        for r in members:  # the latest run of each H (runs come oldest first)
            by_h[r["H"]] = r
        if len(by_h) >= 2:
            series[names[key]] = [by_h[h] for h in sorted(by_h)]
    return series, teachers


def horizon_figure(series: dict[str, list[dict[str, Any]]], teachers: list[dict[str, Any]]):
    """The figure object (panels: score with CI, tetris share; against H). Where the
    score axis needs a log scale, a third panel shows the series near the best on a
    linear one (those whose best mean is at least half the best of all), where their
    differences can be read."""
    means_all = ([r["mean"] for rows in series.values() for r in rows]
                 + [t["mean"] for t in teachers])
    zoom = needs_log_scale(means_all)
    width = 16.0 if zoom else 11.0
    fig = blank_figure(width, 4.4)
    n = 3 if zoom else 2
    ax_s = fig.add_subplot(1, n, 1)
    ax_z = fig.add_subplot(1, n, 2) if zoom else None
    ax_t = fig.add_subplot(1, n, n)
    top = max(means_all) if means_all else 0.0
    colors = ["#1f77b4", "#d62728", "#2ca02c", "#9467bd", "#ff7f0e", "#8c564b"]
    for i, (name, rows) in enumerate(sorted(series.items())):
        # past the sixth series a colour comes back, with another marker and line
        c = colors[i % len(colors)]
        m, ls = ("o", "-") if i < len(colors) else ("s", "--")
        hs = [r["H"] for r in rows]
        means = [r["mean"] for r in rows]
        err = [[max(0.0, r["mean"] - r["ci_low"]) if r["ci_low"] is not None else 0.0
                for r in rows],
               [max(0.0, r["ci_high"] - r["mean"]) if r["ci_high"] is not None else 0.0
                for r in rows]]
        ax_s.errorbar(hs, means, yerr=err, color=c, marker=m, linestyle=ls, capsize=4,
                      label=name)
        if ax_z is not None and max(means) >= 0.5 * top:
            ax_z.errorbar(hs, means, yerr=err, color=c, marker=m, linestyle=ls, capsize=4)
        ax_t.plot(hs, [100.0 * r["tetris_share"] for r in rows], color=c, marker=m,
                  linestyle=ls, label=name)
    for j, t in enumerate(teachers):
        style = dict(color="0.35", linewidth=1.2,
                     linestyle=["--", ":", "-.", (0, (5, 1, 1, 1, 1, 1))][j % 4])
        ax_s.axhline(t["mean"], label=f"{t['name']}: {t['mean']:.0f}", **style)
        if ax_z is not None:
            ax_z.axhline(t["mean"], **style)
        ax_t.axhline(100.0 * t["tetris_share"], label=f"{t['name']}", **style)
    all_h = sorted({r["H"] for rows in series.values() for r in rows})
    for ax in (ax_s, ax_z, ax_t):
        if ax is None:
            continue
        ax.set_xlabel("planning horizon H (placements)")
        if all_h:
            ax.set_xticks(all_h)
        ax.grid(alpha=0.3)
    mean_score_axis(ax_s, means_all)
    ax_t.set_ylabel("lines cleared by tetrises (%)")
    ax_t.set_ylim(0, 100)
    ax_s.set_title("score")
    if ax_z is not None:
        ax_z.set_title("score, the series near the best (linear)")
        ax_z.set_ylabel("mean episode score (95% bootstrap CI)")
    ax_t.set_title("tetris share")
    # one legend under the panels, where it covers no line
    handles, labels = ax_s.get_legend_handles_labels()
    ncol = 3 if zoom else 2
    rows = -(-len(labels) // ncol)
    fig.set_size_inches(width, 4.4 + 0.22 * rows)
    fig.legend(handles, labels, loc="lower center", ncol=ncol, fontsize=8, frameon=False)
    fig.suptitle("Does looking further ahead buy points?", fontsize=12)
    fig.tight_layout(rect=(0.0, (0.05 + 0.22 * rows) / (4.4 + 0.22 * rows) + 0.02, 1.0, 1.0))
    return fig


def write_horizon_figure(registry: Registry, runs: Sequence[dict[str, Any]],
                         path: str | Path, rows: Sequence[dict[str, Any]] | None = None
                         ) -> Path | None:
    """Write the figure when some series has two horizons; None otherwise."""
    series, teachers = horizon_series(registry, runs, rows)
    if not series:
        return None
    return save(horizon_figure(series, teachers), path)


FIGURE = ReportFigure(HORIZON_FIGURE, lambda registry, runs, rows, path:
                      write_horizon_figure(registry, runs, path, rows))
