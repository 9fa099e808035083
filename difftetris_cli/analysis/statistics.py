"""The report's statistics: bootstrap CI, IQM, Spearman rank correlation, progress
quartiles and the decoding of recorded score arrays (definitions: ``table``'s docstring)."""

from __future__ import annotations

import math
from collections.abc import Iterable, Sequence

import numpy as np
import pandas as pd

BOOTSTRAP_RESAMPLES = 10_000
BOOTSTRAP_SEED = 0
CI_LEVEL = 0.95
SPEARMAN_CHUNK = 8192
"""Decisions per batch of the vectorised Spearman correlation (bounds its memory)."""


# ---------------------------------------------------------------------------- statistics
def bootstrap_ci(
    values: Sequence[float] | np.ndarray,
    resamples: int = BOOTSTRAP_RESAMPLES,
    seed: int = BOOTSTRAP_SEED,
    level: float = CI_LEVEL,
) -> tuple[float, float]:
    """Percentile-bootstrap CI of the mean of ``values`` ``(n,)``: ``(low, high)``.

    The project's one bootstrap (the report's CIs and ``compare``'s paired CI).
    ``scipy.stats.bootstrap`` (percentile method) with ``rng=default_rng(seed)`` (the
    ``rng`` keyword needs scipy >= 1.15): resample i is ``values[idx_i]``, ``idx_i`` the
    i-th row of ``integers(0, n, (resamples, n))`` drawn in batches of at most 2 000 000
    indices (bounded memory; the same stream), the bounds numpy's linear quantiles of
    the resampled means (a test recomputes them by hand, bit for bit). NaN for no
    values; ``(x, x)`` for a single value or a constant sample.
    """
    import warnings

    from scipy.stats import bootstrap

    x = np.asarray(values, dtype=np.float64).reshape(-1)
    n = x.size
    if n == 0:
        return math.nan, math.nan
    if n == 1 or np.all(x == x[0]):
        return float(x[0]), float(x[0])
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        res = bootstrap((x,), np.mean, n_resamples=resamples, method="percentile",
                        confidence_level=level, batch=max(1, 2_000_000 // n),
                        rng=np.random.default_rng(seed), vectorized=True)
    ci = res.confidence_interval
    return float(ci.low), float(ci.high)


def iqm(values: Sequence[float] | np.ndarray) -> float:
    """Interquartile mean: drop ``floor(n/4)`` sorted values from each end, average the rest."""
    x = np.sort(np.asarray(values, dtype=np.float64).reshape(-1))
    n = x.size
    if n == 0:
        return math.nan
    cut = n // 4
    return float(x[cut:n - cut].mean())


def average_ranks(values: np.ndarray, valid: np.ndarray) -> np.ndarray:
    """Ranks 1..m of the valid entries of each row, ties averaged; NaN where not valid
    (``scipy.stats.rankdata`` along rows with the invalid entries omitted).

    ``values`` and ``valid`` are ``(N, K)``; returns ``(N, K)`` float64.
    """
    from scipy.stats import rankdata

    v = np.where(valid, np.asarray(values, dtype=np.float64), np.nan)
    if v.size == 0:
        return v
    return np.where(valid, rankdata(v, method="average", axis=1, nan_policy="omit"), np.nan)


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
