"""The report's statistics (on scipy) give the figures of hand-written references."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.stats import spearmanr

from difftetris_cli.analysis.statistics import average_ranks, bootstrap_ci, spearman_rows


def _hand_bootstrap(x, resamples=10_000, seed=0, level=0.95):
    rng = np.random.default_rng(seed)
    means = np.empty(resamples)
    chunk = max(1, 2_000_000 // x.size)
    for start in range(0, resamples, chunk):
        rows = min(chunk, resamples - start)
        means[start:start + rows] = x[rng.integers(0, x.size, size=(rows, x.size))].mean(1)
    return tuple(np.quantile(means, [(1 - level) / 2, 1 - (1 - level) / 2]))


@pytest.mark.parametrize("n", [2, 7, 100, 30_000])
def test_bootstrap_matches_the_hand_written_percentile_bootstrap(n):
    x = np.random.default_rng(n).gamma(2.0, 50.0, size=n).round()
    assert bootstrap_ci(x, resamples=2000 if n > 1000 else 10_000) == pytest.approx(
        _hand_bootstrap(x, resamples=2000 if n > 1000 else 10_000), abs=1e-12)


def test_bootstrap_degenerate_samples():
    assert all(np.isnan(v) for v in bootstrap_ci([]))
    assert bootstrap_ci([5.0]) == (5.0, 5.0)
    assert bootstrap_ci([3.0, 3.0, 3.0]) == (3.0, 3.0)


def test_ranks_and_spearman_agree_with_scipy_per_row():
    rng = np.random.default_rng(1)
    a = rng.integers(0, 6, size=(40, 12)).astype(float)  # many ties
    b = a + rng.normal(size=a.shape)
    a[rng.random(a.shape) < 0.2] = -np.inf  # unusable candidates
    rho = spearman_rows(a, b)
    for i in range(len(a)):
        ok = np.isfinite(a[i]) & np.isfinite(b[i])
        if ok.sum() < 3 or np.ptp(a[i][ok]) == 0:
            assert np.isnan(rho[i])
            continue
        assert rho[i] == pytest.approx(spearmanr(a[i][ok], b[i][ok]).statistic, abs=1e-12)
    ranks = average_ranks(np.array([[3.0, 1.0, 3.0, 7.0]]), np.array([[True, True, True, False]]))
    np.testing.assert_array_equal(ranks[0, :3], [2.5, 1.0, 2.5])
    assert np.isnan(ranks[0, 3])
