"""``improve_rounds.png``: does each round of policy improvement (``difftetris improve``)
play better than the one before?

For every prefix of improve rounds in the registry (eval runs labelled ``PREFIX round
r``, or named by the round's ``improve`` run), the mean episode score of each round with
its 95% bootstrap CI, and beside it the
share of lines cleared by tetrises with the bootstrap CI of its per-episode mean. Rounds
are found by their labels, which ``improve`` writes (the one figure that reads labels:
the round is not part of a run's config). The rounds are taken from the whole registry
(an adopted round 0 may be an unfinished run); expert runs of the selection are drawn as
reference lines.
"""

from __future__ import annotations

from collections import defaultdict
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from ...runs.registry import Registry
from .. import statistics as ST
from .. import table as TB
from .common import ReportFigure, blank_figure, mean_score_axis, run_config, save

ROUNDS_FIGURE = "improve_rounds.png"


def round_rows(registry: Registry, runs: Sequence[dict[str, Any]]
               ) -> tuple[dict[str, list[dict[str, Any]]], list[dict[str, Any]]]:
    """``(prefix -> per-round rows sorted by round, teacher rows)``; a row holds the round,
    the mean score and its CI, the pooled tetris share and the CI of the per-episode
    share, the episodes and the share at the cap."""
    by_prefix: dict[str, dict[int, dict[str, Any]]] = defaultdict(dict)
    teachers = []
    named: dict[str, list[tuple[str, str]]] = defaultdict(list)
    for row in registry.runs("improve"):  # eval run -> the (prefix, round) that name it
        rec = run_config(row)
        if rec.get("eval_run") and rec.get("prefix") is not None:
            named[rec["eval_run"]].append((str(rec["prefix"]), str(rec.get("round"))))
    # the rounds are the registry's (an adopted round 0 may be an interrupted run that a
    # selection of complete runs leaves out); the teachers are the selection's
    selected = {r["run_id"] for r in runs}
    for run in registry.runs("eval"):
        label = run.get("label") or ""
        head, sep, tail = label.rpartition(" round ")
        rounds = named.get(run["run_id"]) or ([(head, tail)] if sep else [])
        if not rounds and run["run_id"] not in selected:
            continue
        cfg = run_config(run)
        if cfg.get("planner") == "expert":
            eps = TB.episode_metrics_frame(registry, run["run_id"])
            if len(eps):
                teachers.append({"name": f"expert ({cfg.get('expert_eval')})",
                                 "mean": float(eps["score"].mean()),
                                 "tetris_share": TB.score_metrics(eps)["tetris_share"]})
            continue
        rounds = [(h, t) for h, t in rounds if t.isdigit()]
        if not rounds:
            continue
        eps = TB.episode_metrics_frame(registry, run["run_id"])
        if not len(eps):
            continue
        scores = eps["score"].to_numpy(np.float64)
        share = 100.0 * eps["tetris_share"].to_numpy(np.float64)
        lo, hi = ST.bootstrap_ci(scores)
        slo, shi = ST.bootstrap_ci(share)
        for head, tail in rounds:  # one eval run may stand as round 0 of several prefixes
            by_prefix[head][int(tail)] = {
                "round": int(tail), "mean": float(scores.mean()), "ci_low": lo, "ci_high": hi,
                "tetris_share": 100.0 * TB.score_metrics(eps)["tetris_share"],
                "share_low": slo, "share_high": shi, "episodes": len(eps),
                "pct_cap": 100.0 * float((eps["termination"] == "max_steps").mean())}
    return ({p: [r[k] for k in sorted(r)] for p, r in by_prefix.items()}, teachers)


def _games(rows: list[dict[str, Any]]) -> str:
    """How many games each round played, in a few words."""
    n = [r["episodes"] for r in rows]
    if len(set(n[1:])) == 1 and len(n) > 1:
        return f"round {rows[0]['round']}: {n[0]} games, then {n[1]} a round"
    return "games per round: " + ", ".join(map(str, n))


def rounds_figure(series: dict[str, list[dict[str, Any]]], teachers: list[dict[str, Any]]):
    fig = blank_figure(11.0, 4.6)
    ax_s, ax_t = fig.add_subplot(1, 2, 1), fig.add_subplot(1, 2, 2)
    colors = ["#1f77b4", "#d62728", "#2ca02c", "#9467bd"]
    for i, (prefix, rows) in enumerate(sorted(series.items())):
        c = colors[i % len(colors)]
        x = [r["round"] for r in rows]
        ax_s.errorbar(x, [r["mean"] for r in rows],
                      yerr=[[r["mean"] - r["ci_low"] for r in rows],
                            [r["ci_high"] - r["mean"] for r in rows]],
                      color=c, marker="o", capsize=4, label=f"{prefix} ({_games(rows)})")
        ax_t.errorbar(x, [r["tetris_share"] for r in rows],
                      yerr=[[max(0.0, r["tetris_share"] - r["share_low"]) for r in rows],
                            [max(0.0, r["share_high"] - r["tetris_share"]) for r in rows]],
                      color=c, marker="o", capsize=4, label=prefix)
    for j, t in enumerate(teachers):
        style = dict(color="0.35", linestyle=["--", ":", "-."][j % 3], linewidth=1.2)
        ax_s.axhline(t["mean"], label=f"{t['name']}: {t['mean']:.0f}", **style)
        ax_t.axhline(100.0 * t["tetris_share"], **style)
    rounds = sorted({r["round"] for rows in series.values() for r in rows})
    for ax in (ax_s, ax_t):
        ax.set_xlabel("round (0: the base planner's games; r: V fitted on rounds < r)")
        ax.set_xticks(rounds[:: max(1, -(-len(rounds) // 12))])
        ax.grid(alpha=0.3)
    mean_score_axis(ax_s, [r["mean"] for rows in series.values() for r in rows])
    ax_t.set_ylabel("lines cleared by tetrises (%, CI of the per-game share)")
    ax_t.set_ylim(0, 100)
    ax_s.set_title("score per round")
    ax_t.set_title("tetris share per round")
    handles, labels = ax_s.get_legend_handles_labels()
    fig.set_size_inches(11.0, 4.6 + 0.2 * len(labels))
    fig.legend(handles, labels, loc="lower center", ncol=2, fontsize=8, frameon=False)
    fig.suptitle("Does each round of policy improvement play better?", fontsize=12)
    fig.tight_layout(rect=(0.0, (0.1 + 0.2 * len(labels)) / (4.6 + 0.2 * len(labels)), 1.0, 1.0))
    return fig


def write_rounds_figure(registry: Registry, runs: Sequence[dict[str, Any]],
                        path: str | Path) -> Path | None:
    """Write the figure when the registry holds improve rounds; None otherwise."""
    series, teachers = round_rows(registry, runs)
    if not series:
        return None
    return save(rounds_figure(series, teachers), path)


FIGURE = ReportFigure(ROUNDS_FIGURE, lambda registry, runs, rows, path:
                      write_rounds_figure(registry, runs, path))
