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
