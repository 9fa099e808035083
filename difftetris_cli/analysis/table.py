"""The paper's Table 1 and the regret analysis, computed from the registry (DESIGN.md §8).

Every figure comes from the ``episodes`` and ``decisions`` rows of a run, read with
pandas; nothing is taken from cached summaries. The functions here are pure: they
take a :class:`~difftetris_cli.runs.registry.Registry` (or frames) and return rows
(``dict``) or text; the CLI (``cli/report.py``) only parses options and prints. Statistics are
``statistics``, output formats ``formats``.

Definitions (where DESIGN §8 is silent, the choice is written here and in the docs):

* Mean / Med. / Steps / %>0: over the run's episodes (``episodes.score``,
  ``episodes.steps``); %>0 is ``100 * mean(score > 0)``.
* ms/dec: mean ``latency_ms`` over every decision of the run. Mask%:
  ``100 * mean(masked_fraction)`` over decisions. Regret mean / p90 and the
  share of decisions with regret > 10: over every decision of the run.
  Quantiles are numpy's default (linear interpolation).
* Lat-norm: ``1000 * mean / ms_per_decision`` (points per second of planning).
* 95% CI: percentile bootstrap of the mean score over episodes,
  ``BOOTSTRAP_RESAMPLES`` (10 000) resamples of the episodes with replacement,
  drawn from ``numpy.random.default_rng(BOOTSTRAP_SEED)`` (seed 0), so a report
  is reproducible; the bounds are the 2.5% and 97.5% linear quantiles of the
  resampled means.
* IQM: interquartile mean of the episode scores, the 25% trimmed mean by count:
  sort the n scores, drop ``floor(n / 4)`` from each end, average the rest
  (``scipy.stats.trim_mean(scores, 0.25)``, as in rliable; n < 4 drops nothing).
* Regret by episode-progress quartile: the decision at position t (0-based, in
  step order) of an episode with L recorded decision rows is in quartile
  ``min(3, floor(4 t / L))``; a quartile's figure is the mean regret of all the
  run's decisions in it.
* Critic alignment: for each decision with ``dqn_values``, the Spearman rank
  correlation between ``dqn_values`` and ``rollout_scores`` over the candidates
  where both are finite (ties get average ranks); decisions with fewer than 3
  such candidates, or where either ranking is constant, are skipped. The
  figure is the mean over the remaining decisions.
* Runs of the ``expert`` and ``dqn`` planners have no constraint, reranker or
  horizon: those columns are empty and K is the number of candidates recorded
  per decision (40 for the expert).
"""

from __future__ import annotations

import json
import math
from collections.abc import Sequence
from typing import Any

import numpy as np
import pandas as pd

from ..errors import UserError
from ..runs.registry import Registry
from .statistics import (
    SPEARMAN_CHUNK,
    bootstrap_ci,
    decode_scores,
    iqm,
    progress_quartiles,
    spearman_rows,
)

REGRET_BIG = 10.0
"""A decision "regret > 10" is counted in ``regret_gt10_pct`` (paper §5.3)."""

ROW_KEYS = (
    "label", "run_id", "constraint", "rerank", "H", "K", "episodes", "mean", "median",
    "steps", "pct_pos", "ms_per_decision", "mask_pct", "regret_mean", "regret_p90",
    "regret_gt10_pct", "lat_norm", "ci_low", "ci_high", "iqm",
    "points_per_line", "tetris_share", "pct_at_cap",
)
"""Keys of a table row (``--format json`` / ``csv``), in this order (the last three are
DESIGN §11's score metrics)."""

REGRET_KEYS = (
    "label", "run_id", "rerank", "decisions", "mean", "p50", "p90", "p99", "max",
    "pct_gt0", "pct_gt10", "q1_mean", "q2_mean", "q3_mean", "q4_mean",
    "spearman_mean", "spearman_decisions",
)
"""Keys of a regret-analysis row (``difftetris regret --format json`` / ``csv``)."""


# ---------------------------------------------------------------------------- the paper
PAPER_LABELS = (
    "No Mask + Heur", "Mask + Heur", "Mask + Heur (K=16)", "Mask + Heur (K=32)",
    "Mask + Heur (H=4)", "Mask + DQN (H=8)", "Mask + DQN (H=4)", "Mask + Hybrid",
)

_PAPER_ROWS = (
    # label, constraint, rerank, H, K, mean, median, steps, %>0, ms/dec, mask%, regret mean, p90
    ("No Mask + Heur", "none", "heuristic", 8, 64, 0.13, 0.0, 16.0, 5, 521, 0.0, 0.00, 0.0),
    ("Mask + Heur", "mask", "heuristic", 8, 64, 0.89, 0.0, 25.9, 28, 2761, 46.3, 0.00, 0.0),
    ("Mask + Heur (K=16)", "mask", "heuristic", 8, 16, 0.31, 0.0, 24.4, 12, 677, 47.5, 0.00, 0.0),
    ("Mask + Heur (K=32)", "mask", "heuristic", 8, 32, 0.44, 0.0, 25.1, 16, 1364, 47.3, 0.00, 0.0),
    ("Mask + Heur (H=4)", "mask", "heuristic", 4, 64, 1.48, 0.0, 27.3, 38, 1663, 45.2, 0.00, 0.0),
    ("Mask + DQN (H=8)", "mask", "dqn", 8, 64, 0.14, 0.0, 23.5, 7, 2492, 48.5, 17.59, 36.6),
    ("Mask + DQN (H=4)", "mask", "dqn", 4, 64, 0.14, 0.0, 22.8, 7, 1564, 46.8, 11.47, 24.6),
    ("Mask + Hybrid", "mask", "hybrid", 8, 64, 0.89, 0.0, 25.5, 29, 2832, 46.2, 0.00, 0.0),
)
_PAPER_REGRET_GT10 = {"Mask + DQN (H=8)": 63.1, "Mask + DQN (H=4)": 48.3}  # paper §5.3 text

PAPER_TABLE1: dict[str, dict[str, Any]] = {}
"""THE PAPER'S published Table 1 (``difftetris-paper.tex``), not our measurements.

Keys as in ``ROW_KEYS``. ``regret_gt10_pct`` is quoted from the paper's §5.3 text
(given only for the two DQN rows, None elsewhere); ``lat_norm`` is derived from the
paper's own Mean and ms/dec (1000 * mean / ms), as the paper's §5.5 does. The paper
reports no CI, IQM or run id; those are None.
"""
for _r in _PAPER_ROWS:
    PAPER_TABLE1[_r[0]] = {
        "label": _r[0], "run_id": None, "constraint": _r[1], "rerank": _r[2], "H": _r[3],
        "K": _r[4], "episodes": 100, "mean": _r[5], "median": _r[6], "steps": _r[7],
        "pct_pos": float(_r[8]), "ms_per_decision": float(_r[9]), "mask_pct": _r[10],
        "regret_mean": _r[11], "regret_p90": _r[12],
        "regret_gt10_pct": _PAPER_REGRET_GT10.get(_r[0]),
        "lat_norm": 1000.0 * _r[5] / _r[9], "ci_low": None, "ci_high": None, "iqm": None,
        "points_per_line": None, "tetris_share": None, "pct_at_cap": None,
    }
del _r

PAPER_KEYS = (
    "mean", "median", "steps", "pct_pos", "ms_per_decision", "mask_pct", "regret_mean",
    "regret_p90", "regret_gt10_pct", "lat_norm",
)
"""Figures of the paper added as ``paper_<key>`` by ``--compare-paper`` (json / csv)."""


# ---------------------------------------------------------------------------- selection
def _paper_rank(label: str | None) -> int:
    return PAPER_LABELS.index(label) if label in PAPER_LABELS else len(PAPER_LABELS)


def _group_key(run: dict[str, Any]) -> str:
    """Runs compared as "the same row": same label, or (no label) the same config hash."""
    return f"label:{run['label']}" if run["label"] else f"config:{run['config_hash']}"


def eval_runs(registry: Registry) -> list[dict[str, Any]]:
    """Every eval run, oldest first; UserError when there is none."""
    runs = registry.runs("eval") if "runs" in registry.db.table_names() else []
    if not runs:
        raise UserError(f"no eval runs in {registry.path}; run `difftetris eval` "
                        "(or `make table`) first")
    return runs


def select_runs(
    registry: Registry,
    labels: Sequence[str] = (),
    run_ids: Sequence[str] = (),
    all_runs: bool = False,
) -> list[dict[str, Any]]:
    """The eval runs a report covers (``runs`` rows), in display order.

    * default: the latest complete run of each label (unlabelled runs: of each config),
      the paper's eight labels first in the paper's order, then by start time;
    * ``labels``: the latest complete run of each given label, in the given order
      (with ``all_runs``: every complete run of those labels);
    * ``run_ids``: exactly those runs, whatever their status, in the given order;
    * ``all_runs`` alone: every complete eval run.
    ``run_ids`` and ``labels`` combine (runs first). Unknown ids or labels are errors.
    """
    runs = eval_runs(registry)
    by_id = {r["run_id"]: r for r in runs}
    chosen: list[dict[str, Any]] = []

    def add(run: dict[str, Any]) -> None:
        if all(c["run_id"] != run["run_id"] for c in chosen):
            chosen.append(run)

    for rid in run_ids:
        if rid not in by_id:
            other = registry.get_run(rid)
            if other is not None:
                raise UserError(f"run {rid} is a {other['command']} run, not an eval run")
            raise UserError(f"no eval run with id {rid!r} in {registry.path}")
        add(by_id[rid])
    complete = [r for r in runs if r["status"] == "complete"]
    for label in labels:
        with_label = [r for r in runs if r["label"] == label]
        if not with_label:
            known = sorted({r["label"] for r in runs if r["label"]})
            raise UserError(f"no eval run labelled {label!r} in {registry.path} "
                            f"(labels: {', '.join(known) or 'none'})")
        done = [r for r in complete if r["label"] == label]
        if not done:
            raise UserError(f"no complete eval run labelled {label!r} (latest "
                            f"{with_label[-1]['run_id']} is {with_label[-1]['status']}); "
                            "pass it with --run RUN_ID")
        for run in (done if all_runs else done[-1:]):
            add(run)
    if run_ids or labels:
        return chosen
    if not complete:
        raise UserError(f"no complete eval run in {registry.path} ({len(runs)} unfinished); "
                        "pick one with --run RUN_ID")
    if all_runs:
        picked = complete
    else:
        latest: dict[str, dict[str, Any]] = {}
        for run in complete:  # oldest first, so the last one wins
            latest[_group_key(run)] = run
        picked = list(latest.values())
    order = {r["run_id"]: i for i, r in enumerate(runs)}
    return sorted(picked, key=lambda r: (_paper_rank(r["label"]), order[r["run_id"]]))


def get_eval_run(registry: Registry, run_id: str) -> dict[str, Any]:
    """The ``runs`` row of an eval run, or a UserError naming the problem."""
    run = registry.get_run(run_id)
    if run is None:
        raise UserError(f"no eval run with id {run_id!r} in {registry.path}")
    if run["command"] != "eval":
        raise UserError(f"run {run_id} is a {run['command']} run, not an eval run")
    return run


# ---------------------------------------------------------------------------- frames
def episodes_frame(registry: Registry, run_id: str) -> pd.DataFrame:
    """The run's ``episodes`` rows (episode, seed, score, lines, steps, termination)."""
    return pd.read_sql_query(
        "SELECT episode, seed, score, lines, steps, termination FROM episodes "
        "WHERE run_id = ? ORDER BY episode", registry.db.conn, params=[run_id])


def episode_metrics_frame(registry: Registry, run_id: str) -> pd.DataFrame:
    """``episodes_frame`` plus each episode's tetrises (its decisions that cleared 4 lines)
    and DESIGN §11's per-episode score metrics: ``points_per_line`` (score / lines) and
    ``tetris_share`` (4 x tetrises / lines), both 0 where the episode cleared no line."""
    eps = episodes_frame(registry, run_id)
    tetrises = pd.read_sql_query(
        "SELECT episode, COUNT(*) AS tetrises FROM decisions WHERE run_id = ? AND lines = 4 "
        "GROUP BY episode", registry.db.conn, params=[run_id])
    eps = eps.merge(tetrises, on="episode", how="left")
    eps["tetrises"] = eps["tetrises"].fillna(0).astype(np.int64)
    lines = eps["lines"].to_numpy(dtype=np.float64)
    safe = np.where(lines > 0, lines, 1.0)
    eps["points_per_line"] = np.where(lines > 0, eps["score"].to_numpy(np.float64) / safe, 0.0)
    eps["tetris_share"] = np.where(lines > 0, 4.0 * eps["tetrises"].to_numpy(np.float64) / safe,
                                   0.0)
    return eps


def score_metrics(eps: pd.DataFrame) -> dict[str, float]:
    """DESIGN §11 over a run's finished episodes (``episode_metrics_frame``): points per
    line (sum of scores / sum of lines), tetris share (4 x tetrises / sum of lines), both
    0 when no line was cleared, and the share of episodes at the cap (termination
    ``max_steps``) in percent (NaN without episodes)."""
    lines = float(eps["lines"].sum())
    return {
        "points_per_line": float(eps["score"].sum()) / lines if lines > 0 else 0.0,
        "tetris_share": 4.0 * float(eps["tetrises"].sum()) / lines if lines > 0 else 0.0,
        "pct_at_cap": (100.0 * float((eps["termination"] == "max_steps").mean())
                       if len(eps) else math.nan),
    }


def decisions_frame(registry: Registry, run_id: str, scores: bool = False) -> pd.DataFrame:
    """The run's ``decisions`` rows in (episode, step) order; blobs only with ``scores``."""
    cols = "episode, step, regret, latency_ms, masked_fraction, n_usable, chosen"
    if scores:
        cols += ", rollout_scores, dqn_values"
    # only finished episodes: an unfinished one's decisions (if any) are replayed on resume
    return pd.read_sql_query(
        f"SELECT {cols} FROM decisions WHERE run_id = ? AND episode IN "
        "(SELECT episode FROM episodes WHERE run_id = ?) ORDER BY episode, step",
        registry.db.conn, params=[run_id, run_id])


def _nan_mean(x: np.ndarray) -> float:
    return float(np.mean(x)) if len(x) else math.nan


def _quantile(x: np.ndarray, q: float) -> float:
    return float(np.quantile(x, q)) if len(x) else math.nan


def _config(run: dict[str, Any]) -> dict[str, Any]:
    try:
        return json.loads(run["config"] or "{}")
    except json.JSONDecodeError:
        return {}


def _describe(run: dict[str, Any], registry: Registry) -> dict[str, Any]:
    cfg = _config(run)
    planner = cfg.get("planner", "diffusion")
    if planner == "diffusion":
        return {"constraint": cfg.get("constraint"), "rerank": cfg.get("rerank"),
                "H": cfg.get("H"), "K": cfg.get("K")}
    row = list(registry.db.query(
        "SELECT length(rollout_scores) / 4 AS k FROM decisions WHERE run_id = ? LIMIT 1",
        [run["run_id"]]))
    return {"constraint": None, "rerank": planner, "H": None,
            "K": int(row[0]["k"]) if row else None}


def run_row(registry: Registry, run: dict[str, Any]) -> dict[str, Any]:
    """One table row (``ROW_KEYS``) of an eval run, from its episodes and decisions."""
    eps = episode_metrics_frame(registry, run["run_id"])
    dec = decisions_frame(registry, run["run_id"])
    scores = eps["score"].to_numpy(dtype=np.float64)
    regret = dec["regret"].to_numpy(dtype=np.float64)
    mean = _nan_mean(scores)
    ms = _nan_mean(dec["latency_ms"].to_numpy(dtype=np.float64))
    ci_low, ci_high = bootstrap_ci(scores)
    row = {
        "label": run["label"], "run_id": run["run_id"],
        **_describe(run, registry),
        "episodes": int(len(eps)),
        "mean": mean,
        "median": float(np.median(scores)) if len(scores) else math.nan,
        "steps": _nan_mean(eps["steps"].to_numpy(dtype=np.float64)),
        "pct_pos": 100.0 * _nan_mean(scores > 0) if len(scores) else math.nan,
        "ms_per_decision": ms,
        "mask_pct": 100.0 * _nan_mean(dec["masked_fraction"].to_numpy(dtype=np.float64)),
        "regret_mean": _nan_mean(regret),
        "regret_p90": _quantile(regret, 0.9),
        "regret_gt10_pct": 100.0 * _nan_mean(regret > REGRET_BIG) if len(regret) else math.nan,
        "lat_norm": 1000.0 * mean / ms if ms and math.isfinite(ms) and ms > 0 else math.nan,
        "ci_low": ci_low, "ci_high": ci_high,
        "iqm": iqm(scores),
        **score_metrics(eps),
    }
    return {k: row[k] for k in ROW_KEYS}


def table_rows(registry: Registry, runs: Sequence[dict[str, Any]]) -> list[dict[str, Any]]:
    """``run_row`` of each run, in order."""
    return [run_row(registry, run) for run in runs]


def with_paper(rows: Sequence[dict[str, Any]]) -> list[dict[str, Any]]:
    """Rows for ``--compare-paper``: each gets ``paper_<key>`` (the paper's Table 1,
    None for labels the paper does not have); a paper label we have not measured gets
    a row of its own with our figures None. Paper labels come first, in its order."""
    out: list[dict[str, Any]] = []
    rows = list(rows)
    for label in PAPER_LABELS:
        ours = [r for r in rows if r["label"] == label]
        if not ours:
            ours = [{**{k: None for k in ROW_KEYS}, "label": label}]
        for r in ours:
            out.append({**r, **{f"paper_{k}": PAPER_TABLE1[label][k] for k in PAPER_KEYS}})
    for r in rows:
        if r["label"] not in PAPER_LABELS:
            out.append({**r, **{f"paper_{k}": None for k in PAPER_KEYS}})
    return out


# ---------------------------------------------------------------------------- regret analysis
def regret_row(registry: Registry, run: dict[str, Any]) -> dict[str, Any]:
    """The §5.3 regret analysis of one eval run (``REGRET_KEYS``)."""
    dec = decisions_frame(registry, run["run_id"], scores=True)
    regret = dec["regret"].to_numpy(dtype=np.float64)
    quart = progress_quartiles(dec)
    q_means = [_nan_mean(regret[quart == q]) for q in range(4)]
    has_dqn = dec["dqn_values"].notna().to_numpy() if len(dec) else np.zeros(0, bool)
    spearman_mean, spearman_n = None, 0
    if has_dqn.any():
        sub = dec[has_dqn]
        rhos = []
        for start in range(0, len(sub), SPEARMAN_CHUNK):  # bounded memory on long runs
            part = sub.iloc[start:start + SPEARMAN_CHUNK]
            rhos.append(spearman_rows(decode_scores(part["dqn_values"]),
                                      decode_scores(part["rollout_scores"])))
        rho = np.concatenate(rhos)
        rho = rho[np.isfinite(rho)]
        spearman_n = int(rho.size)
        spearman_mean = float(rho.mean()) if rho.size else math.nan
    row = {
        "label": run["label"], "run_id": run["run_id"],
        "rerank": _describe(run, registry)["rerank"],
        "decisions": int(len(dec)),
        "mean": _nan_mean(regret),
        "p50": _quantile(regret, 0.5), "p90": _quantile(regret, 0.9),
        "p99": _quantile(regret, 0.99),
        "max": float(regret.max()) if len(regret) else math.nan,
        "pct_gt0": 100.0 * _nan_mean(regret > 0) if len(regret) else math.nan,
        "pct_gt10": 100.0 * _nan_mean(regret > REGRET_BIG) if len(regret) else math.nan,
        "q1_mean": q_means[0], "q2_mean": q_means[1], "q3_mean": q_means[2],
        "q4_mean": q_means[3],
        "spearman_mean": spearman_mean, "spearman_decisions": spearman_n,
    }
    return {k: row[k] for k in REGRET_KEYS}


# ---------------------------------------------------------------------------- show
def decision_rows(registry: Registry, run_id: str, episode: int,
                  step: int | None = None) -> list[dict[str, Any]]:
    """The recorded ``decisions`` rows of one episode (or one step of it), in step order."""
    sql = "SELECT * FROM decisions WHERE run_id = ? AND episode = ?"
    args: list[Any] = [run_id, episode]
    if step is not None:
        sql += " AND step = ?"
        args.append(step)
    return list(registry.db.query(sql + " ORDER BY step", args))


def recorded_episodes(registry: Registry, run_id: str) -> list[int]:
    """Episodes with at least one recorded decision, ascending."""
    return [r["episode"] for r in registry.db.query(
        "SELECT DISTINCT episode FROM decisions WHERE run_id = ? ORDER BY episode", [run_id])]


def episode_row(registry: Registry, run_id: str, episode: int) -> dict[str, Any] | None:
    """The ``episodes`` row of one episode, or None if it did not finish."""
    rows = list(registry.db.query("SELECT * FROM episodes WHERE run_id = ? AND episode = ?",
                                  [run_id, episode]))
    return rows[0] if rows else None
