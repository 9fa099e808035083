"""The paper's Table 1 and the regret analysis, computed from the registry (DESIGN.md §8).

Every figure comes from the ``episodes`` and ``decisions`` rows of a run, read with
pandas; nothing is taken from cached summaries. The functions here are pure: they
take a :class:`~difftetris_cli.experiments.registry.Registry` (or frames) and return rows
(``dict``) or text; the CLI (``cli_report``) only parses options and prints.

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
import re
from collections.abc import Iterable, Sequence
from typing import Any

import numpy as np
import pandas as pd

from ..errors import UserError
from ..experiments.registry import Registry
from ..game import engine as T

BOOTSTRAP_RESAMPLES = 10_000
BOOTSTRAP_SEED = 0
CI_LEVEL = 0.95
SPEARMAN_CHUNK = 8192
REGRET_BIG = 10.0
"""A decision "regret > 10" is counted in ``regret_gt10_pct`` (paper §5.3)."""

ROW_KEYS = (
    "label", "run_id", "constraint", "rerank", "H", "K", "episodes", "mean", "median",
    "steps", "pct_pos", "ms_per_decision", "mask_pct", "regret_mean", "regret_p90",
    "regret_gt10_pct", "lat_norm", "ci_low", "ci_high", "iqm",
)
"""Keys of a table row (``--format json`` / ``csv``), in this order."""

REGRET_KEYS = (
    "label", "run_id", "rerank", "decisions", "mean", "p50", "p90", "p99", "max",
    "pct_gt0", "pct_gt10", "q1_mean", "q2_mean", "q3_mean", "q4_mean",
    "spearman_mean", "spearman_decisions",
)
"""Keys of a regret-analysis row (``difftetris regret --format json`` / ``csv``)."""

FORMATS = ("markdown", "csv", "latex", "json")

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
    }
del _r

PAPER_KEYS = (
    "mean", "median", "steps", "pct_pos", "ms_per_decision", "mask_pct", "regret_mean",
    "regret_p90", "regret_gt10_pct", "lat_norm",
)
"""Figures of the paper added as ``paper_<key>`` by ``--compare-paper`` (json / csv)."""


# ---------------------------------------------------------------------------- statistics
def bootstrap_ci(
    values: Sequence[float] | np.ndarray,
    resamples: int = BOOTSTRAP_RESAMPLES,
    seed: int = BOOTSTRAP_SEED,
    level: float = CI_LEVEL,
) -> tuple[float, float]:
    """Percentile-bootstrap CI of the mean of ``values`` ``(n,)``: ``(low, high)``.

    Resample i is ``values[idx_i]`` with ``idx_i`` the i-th row of
    ``default_rng(seed).integers(0, n, size=(resamples, n))``; drawn in chunks
    of rows (the same stream) so memory stays bounded. NaN for no values.
    """
    x = np.asarray(values, dtype=np.float64).reshape(-1)
    n = x.size
    if n == 0:
        return math.nan, math.nan
    rng = np.random.default_rng(seed)
    means = np.empty(resamples, dtype=np.float64)
    chunk = max(1, 2_000_000 // n)
    for start in range(0, resamples, chunk):
        rows = min(chunk, resamples - start)
        idx = rng.integers(0, n, size=(rows, n))
        means[start:start + rows] = x[idx].mean(axis=1)
    tail = (1.0 - level) / 2.0
    low, high = np.quantile(means, [tail, 1.0 - tail])
    return float(low), float(high)


def iqm(values: Sequence[float] | np.ndarray) -> float:
    """Interquartile mean: drop ``floor(n/4)`` sorted values from each end, average the rest."""
    x = np.sort(np.asarray(values, dtype=np.float64).reshape(-1))
    n = x.size
    if n == 0:
        return math.nan
    cut = n // 4
    return float(x[cut:n - cut].mean())


def average_ranks(values: np.ndarray, valid: np.ndarray) -> np.ndarray:
    """Ranks 1..m of the valid entries of each row, ties averaged; NaN where not valid.

    ``values`` and ``valid`` are ``(N, K)``; returns ``(N, K)`` float64.
    """
    v = np.where(valid, np.asarray(values, dtype=np.float64), np.inf)
    n, k = v.shape
    order = np.argsort(v, axis=1, kind="stable")
    s = np.take_along_axis(v, order, axis=1)
    pos = np.broadcast_to(np.arange(k), (n, k))
    new_group = np.ones((n, k), dtype=bool)
    new_group[:, 1:] = s[:, 1:] != s[:, :-1]
    last_of_group = np.ones((n, k), dtype=bool)
    last_of_group[:, :-1] = new_group[:, 1:]
    first = np.maximum.accumulate(np.where(new_group, pos, 0), axis=1)
    last = np.minimum.accumulate(np.where(last_of_group, pos, k - 1)[:, ::-1], axis=1)[:, ::-1]
    sorted_ranks = (first + last) / 2.0 + 1.0
    ranks = np.empty((n, k), dtype=np.float64)
    np.put_along_axis(ranks, order, sorted_ranks, axis=1)
    return np.where(valid, ranks, np.nan)


def spearman_rows(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Spearman correlation of each row pair of ``(N, K)`` arrays over entries finite in both.

    Returns ``(N,)``; NaN for rows with fewer than 3 such entries or a constant ranking.
    """
    a = np.asarray(a, dtype=np.float64)
    b = np.asarray(b, dtype=np.float64)
    valid = np.isfinite(a) & np.isfinite(b)
    m = valid.sum(axis=1)
    ra = average_ranks(a, valid)
    rb = average_ranks(b, valid)
    with np.errstate(invalid="ignore", divide="ignore"):
        da = np.where(valid, ra - np.nansum(ra, axis=1, keepdims=True) / m[:, None], 0.0)
        db = np.where(valid, rb - np.nansum(rb, axis=1, keepdims=True) / m[:, None], 0.0)
        sa = (da * da).sum(axis=1)
        sb = (db * db).sum(axis=1)
        rho = (da * db).sum(axis=1) / np.sqrt(sa * sb)
    ok = (m >= 3) & (sa > 1e-12) & (sb > 1e-12)
    return np.where(ok, rho, np.nan)


def progress_quartiles(decisions: pd.DataFrame) -> np.ndarray:
    """Quartile 0..3 of each decision row: ``min(3, floor(4 t / L))`` within its episode.

    ``decisions`` needs ``episode`` and ``step``; t is the row's position in step order
    within its episode and L the episode's number of rows. Returns ``(N,)`` aligned with
    ``decisions``' rows.
    """
    if decisions.empty:
        return np.zeros(0, dtype=np.int64)
    t = decisions.groupby("episode")["step"].rank(method="first").to_numpy() - 1
    length = decisions.groupby("episode")["step"].transform("size").to_numpy()
    return np.minimum(3, (4 * t) // length).astype(np.int64)


def decode_scores(blobs: Iterable[bytes | None]) -> np.ndarray:
    """float32 little-endian blobs of one run -> ``(N, K)`` float64 (NaN rows for NULL)."""
    blobs = list(blobs)
    if blobs and all(b is not None for b in blobs) and len({len(b) for b in blobs}) == 1:
        k = len(blobs[0]) // 4
        return np.frombuffer(b"".join(blobs), dtype="<f4").reshape(len(blobs), k).astype(
            np.float64)
    arrays = [None if b is None else np.frombuffer(b, dtype="<f4") for b in blobs]
    k = max((a.size for a in arrays if a is not None), default=0)
    out = np.full((len(arrays), k), np.nan, dtype=np.float64)
    for i, a in enumerate(arrays):
        if a is not None:
            out[i, :a.size] = a
    return out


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
    eps = episodes_frame(registry, run["run_id"])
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


# ---------------------------------------------------------------------------- one decision
def action_text(action: int) -> str:
    """``r=1 x=3`` for action id 13."""
    return f"r={action // T.COLS} x={action % T.COLS}"


def placement(board: np.ndarray, piece: int, action: int) -> dict[str, Any]:
    """Simulate the executed action on ``board`` ``(20, 10)``.

    Returns ``feasible``; when feasible also ``cells`` (``(20, 10)`` bool, the locked
    piece), ``cleared`` (row indices full after the lock), ``after`` (the board after
    clearing) and ``lines``.
    """
    rows = T.pack_rows(board[None])
    if not T.valid_mask_rows(rows, np.array([piece]))[0, action]:
        return {"feasible": False}
    top = int(T.landing_rows(rows, np.array([piece]), np.array([action]))[0])
    cells = np.zeros((T.ROWS, T.COLS), dtype=bool)
    for i in range(int(T.PIECE_HEIGHTS[piece, action])):
        mask = int(T.PIECE_ROWS[piece, action, i])
        cells[top + i] = [(mask >> c) & 1 == 1 for c in range(T.COLS)]
    locked = board | cells
    after, lines, _ = T.place_rows(rows, np.array([piece]), np.array([action]))
    return {"feasible": True, "cells": cells,
            "cleared": [int(y) for y in np.flatnonzero(locked.all(axis=1))],
            "after": T.unpack_rows(after)[0], "lines": int(lines[0])}


# ---------------------------------------------------------------------------- formatting
def _missing(v: Any) -> bool:
    return v is None or (isinstance(v, float) and not math.isfinite(v))


def fmt_number(v: Any, digits: int, suffix: str = "") -> str:
    """``v`` with ``digits`` decimals and ``suffix``; an em dash for None or NaN."""
    return "—" if _missing(v) else f"{v:.{digits}f}{suffix}"


_f = fmt_number


def _ms(v: Any) -> str:
    if _missing(v):
        return "—"
    return f"{v:.0f}" if v >= 100 else f"{v:.1f}" if v >= 10 else f"{v:.2f}"


def _text(v: Any) -> str:
    return "—" if _missing(v) else str(v)


TABLE_HEADERS = (
    "Configuration", "Constraint", "Rerank", "H", "K", "Mean", "Med.", "Steps", "%>0",
    "ms/dec", "Mask%", "Regret (mean / p90)",
    "Regret>10 %", "Lat-norm", "95% CI", "IQM", "Episodes",
)
"""Markdown / LaTeX headers: the paper's twelve, then ours."""


def _table_cells(r: dict[str, Any], name: str) -> list[str]:
    regret = ("—" if _missing(r["regret_mean"])
              else f"{r['regret_mean']:.2f} / {_f(r['regret_p90'], 1)}")
    ci = ("—" if _missing(r["ci_low"])
          else f"[{r['ci_low']:.2f}, {r['ci_high']:.2f}]")
    return [
        name, _text(r["constraint"]), _text(r["rerank"]), _text(r["H"]), _text(r["K"]),
        _f(r["mean"], 2), _f(r["median"], 1), _f(r["steps"], 1), _f(r["pct_pos"], 0, "%"),
        _ms(r["ms_per_decision"]), _f(r["mask_pct"], 1, "%"), regret,
        _f(r["regret_gt10_pct"], 1, "%"), _f(r["lat_norm"], 3), ci, _f(r["iqm"], 2),
        _text(r["episodes"]),
    ]


def display_name(r: dict[str, Any]) -> str:
    """A row's Configuration: its label, or its run id when unlabelled."""
    return r["label"] or (r["run_id"] or "—")


def _display_rows(rows: Sequence[dict[str, Any]], compare_paper: bool) -> list[list[str]]:
    """Cells of every displayed row; with ``compare_paper`` our rows of each paper label
    are followed by one row of the paper's figures (labelled ``<label> (paper)``)."""
    if not compare_paper:
        return [_table_cells(r, display_name(r)) for r in rows]
    out: list[list[str]] = []
    merged = with_paper(rows)
    for label in PAPER_LABELS:
        out += [_table_cells(r, display_name(r)) for r in merged if r["label"] == label]
        out.append(_table_cells(PAPER_TABLE1[label], f"{label} (paper)"))
    out += [_table_cells(r, display_name(r)) for r in merged if r["label"] not in PAPER_LABELS]
    return out


def _markdown(headers: Sequence[str], cells: Sequence[Sequence[str]], left: int) -> str:
    def esc(s: str) -> str:
        return s.replace("|", "\\|")

    lines = ["| " + " | ".join(esc(h) for h in headers) + " |",
             "|" + "|".join(":---" if i < left else "---:" for i in range(len(headers))) + "|"]
    lines += ["| " + " | ".join(esc(c) for c in row) + " |" for row in cells]
    return "\n".join(lines) + "\n"


_LATEX_ESCAPES = {"\\": r"\textbackslash{}", "&": r"\&", "%": r"\%", "$": r"\$", "#": r"\#",
                  "_": r"\_", "{": r"\{", "}": r"\}", "~": r"\textasciitilde{}",
                  "^": r"\textasciicircum{}", "—": "--"}


def latex_escape(s: str) -> str:
    """Escape LaTeX specials; ``(K=16)`` becomes ``($K$=16)`` as in the paper."""
    out = "".join(_LATEX_ESCAPES.get(ch, ch) for ch in s)
    return re.sub(r"\((H|K)=", r"($\1$=", out)


def _latex(headers: Sequence[str], cells: Sequence[Sequence[str]], left: int,
           caption: str) -> str:
    spec = "l" * left + "c" * (len(headers) - left)
    head = [latex_escape(h) for h in headers]
    head = ["$H$" if h == "H" else "$K$" if h == "K" else h for h in head]
    lines = [
        r"\begin{table*}[t]",
        r"\caption{" + latex_escape(caption) + "}",
        r"\centering",
        r"\resizebox{\textwidth}{!}{%",
        r"\begin{tabular}{" + spec + "}",
        r"\toprule",
        " & ".join(head) + r" \\",
        r"\midrule",
    ]
    lines += [" & ".join(latex_escape(c) for c in row) + r" \\" for row in cells]
    lines += [r"\bottomrule", r"\end{tabular}}", r"\end{table*}"]
    return "\n".join(lines) + "\n"


def _jsonable(v: Any) -> Any:
    if isinstance(v, float | np.floating):
        return float(v) if math.isfinite(v) else None
    if isinstance(v, np.integer):
        return int(v)
    return v


def _records(rows: Sequence[dict[str, Any]]) -> list[dict[str, Any]]:
    return [{k: _jsonable(v) for k, v in r.items()} for r in rows]


def _csv(rows: Sequence[dict[str, Any]], keys: Sequence[str]) -> str:
    frame = pd.DataFrame(_records(rows), columns=list(keys))
    return frame.to_csv(index=False)


def format_table(rows: Sequence[dict[str, Any]], fmt: str = "markdown",
                 compare_paper: bool = False) -> str:
    """The report in ``fmt`` (markdown, csv, latex, json)."""
    if fmt not in FORMATS:
        raise UserError(f"--format must be one of {', '.join(FORMATS)} (got {fmt!r})")
    if fmt in ("json", "csv"):
        data = with_paper(rows) if compare_paper else list(rows)
        keys = list(ROW_KEYS) + ([f"paper_{k}" for k in PAPER_KEYS] if compare_paper else [])
        if fmt == "csv":
            return _csv(data, keys)
        return json.dumps([{k: r.get(k) for k in keys} for r in _records(data)], indent=2) + "\n"
    cells = _display_rows(rows, compare_paper)
    if fmt == "markdown":
        return _markdown(TABLE_HEADERS, cells, left=3)
    caption = ("Evaluation results computed from the run registry (DiffTetris)."
               + (" Rows marked (paper) are the paper's published Table 1." if compare_paper
                  else ""))
    return _latex(TABLE_HEADERS, cells, left=3, caption=caption)


REGRET_HEADERS = (
    "Configuration", "Run", "Decisions", "Mean", "p50", "p90", "p99", "Max", "Regret>0 %",
    "Regret>10 %", "Q1", "Q2", "Q3", "Q4", "Spearman (critic, rollout)", "Decisions (rho)",
)


def format_regret(rows: Sequence[dict[str, Any]], fmt: str = "markdown") -> str:
    """The regret analysis in ``fmt``."""
    if fmt not in FORMATS:
        raise UserError(f"--format must be one of {', '.join(FORMATS)} (got {fmt!r})")
    if fmt == "csv":
        return _csv(rows, REGRET_KEYS)
    if fmt == "json":
        return json.dumps(_records(rows), indent=2) + "\n"
    cells = [[
        display_name(r), r["run_id"], str(r["decisions"]), _f(r["mean"], 2), _f(r["p50"], 2),
        _f(r["p90"], 2), _f(r["p99"], 2), _f(r["max"], 2), _f(r["pct_gt0"], 1, "%"),
        _f(r["pct_gt10"], 1, "%"), _f(r["q1_mean"], 2), _f(r["q2_mean"], 2),
        _f(r["q3_mean"], 2), _f(r["q4_mean"], 2), _f(r["spearman_mean"], 3),
        str(r["spearman_decisions"]),
    ] for r in rows]
    if fmt == "markdown":
        return _markdown(REGRET_HEADERS, cells, left=2)
    return _latex(REGRET_HEADERS, cells, left=2,
                  caption="Decision regret (max rollout score minus the chosen candidate's) "
                  "by run; Q1-Q4: mean regret by episode-progress quartile.")
