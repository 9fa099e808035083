"""benchmarks/value_ceiling.py measures saved sibling rollouts against their own noise:

* the noise floor separates a sibling's lasting advantage (the signal) from the futures'
  noise, each at its known size, and the groups' levels and common futures drop out;
* a chooser is scored on futures it did not choose by: ranking by pure noise wins nothing;
* the within-group fit recovers a linear value and ignores each group's level;
* the richer values' columns are the terms and their products (or the terms times the
  stack height);
* end to end, on a file of boards whose return is a linear value plus noise, the linear
  value sits at the noise floor and wins points, and the futures that ended are counted
  at the file's own pricing; a file without siblings is refused.
"""

from __future__ import annotations

import json

import numpy as np
import pytest
from helpers import benchmark_script, some_boards


@pytest.fixture(scope="module")
def vc():
    with benchmark_script("value_ceiling") as mod:
        yield mod


def grouped(n_groups: int, size: int) -> np.ndarray:
    return np.repeat(np.arange(n_groups), size)


def test_the_noise_floor_splits_signal_from_noise(vc):
    rng = np.random.default_rng(0)
    n_groups, size, futures, sig, noise = 4000, 4, 6, 12.0, 30.0
    group = grouped(n_groups, size)
    level = rng.normal(0, 500, n_groups)[group, None]  # the group's board: any level
    common = rng.normal(0, 80, (n_groups, futures))[group]  # one future, every sibling
    lasting = rng.normal(0, sig, group.size)[:, None]
    real = level + common + lasting + rng.normal(0, noise, (group.size, futures))
    got = vc.noise_floor(group, real)
    # centring within groups of 4 keeps 3/4 of each variance
    assert got["signal"] == pytest.approx(sig * 0.75 ** 0.5, rel=0.06)
    assert got["noise"] == pytest.approx(noise * (0.75 / futures) ** 0.5, rel=0.03)
    assert got["spread"] ** 2 == pytest.approx(got["signal"] ** 2 + got["noise"] ** 2)


def test_noise_alone_wins_nothing_on_the_other_half(vc):
    rng = np.random.default_rng(1)
    group = grouped(3000, 4)
    real = rng.normal(0, 30, (group.size, 4))  # no sibling is better than another
    first = real[:, :2].mean(axis=1)
    # scored on the futures it chose by, noise looks like a gain ...
    chosen_on = np.concatenate([real[:, :2], real[:, :2]], axis=1)  # its halves the same
    assert vc.second_half_gain(group, first, chosen_on)[0] > 10
    # ... and on the others it is none, within its standard error (30 * sqrt(3/8) / sqrt(3000))
    gain, se = vc.second_half_gain(group, first, real)
    assert se == pytest.approx(30 * (3 / 8) ** 0.5 / 3000 ** 0.5, rel=0.1)
    assert abs(gain) < 4 * se
    # a real advantage is still seen there: 5 points over its group's mean of 1.25
    edge = np.tile([5.0, 0.0, 0.0, 0.0], 3000)
    gain, se = vc.second_half_gain(group, edge, real + edge[:, None])
    assert gain == pytest.approx(3.75, abs=4 * se)
    assert vc.gain(group, edge, real + edge[:, None]) == f"{gain:.2f} +- {se:.2f}"


def test_the_within_fit_recovers_a_linear_value(vc):
    rng = np.random.default_rng(2)
    group = grouped(500, 4)
    x = rng.normal(size=(group.size, 3))
    x[:, 1] = 7.0  # a constant column
    y = x @ np.array([2.0, 0.0, -3.0]) + rng.normal(0, 1000, 500)[group]
    coef = vc.within_fit(group, x, y, 1e-9)
    np.testing.assert_allclose(coef, [2.0, 0.0, -3.0], atol=1e-6)


def test_the_richer_values_columns(vc):
    x = np.arange(6.0).reshape(2, 3) + 1
    stack = np.array([2.0, 5.0])
    np.testing.assert_array_equal(vc.design("linear", x, stack), x)
    q = vc.design("quadratic", x, stack)
    assert q.shape == (2, 3 + 6)
    np.testing.assert_array_equal(q[:, 3:], [[1, 2, 3, 4, 6, 9], [16, 20, 24, 25, 30, 36]])
    np.testing.assert_array_equal(vc.design("by-stack", x, stack)[:, 3:], x * stack[:, None])
    with pytest.raises(ValueError, match="unknown value"):
        vc.design("cubic", x, stack)


def rollouts_file(vc, path, siblings: int, seed: int = 3):
    """Sibling rollouts whose return after each placement is a linear value of the board's
    terms plus the futures' noise, in ``fitted_value.py --save``'s format."""
    rng = np.random.default_rng(seed)
    rows = some_boards(400, seed=seed)
    group = grouped(100, 4)
    x = vc.features(rows, 9)
    value = x @ rng.normal(0, 3, x.shape[1])
    y = value[:, None] + rng.normal(0, 20, (400, 4))
    # one future whose game ended, priced at the saved 4000, in a held-out group
    g = int(np.flatnonzero(vc.held_out_groups(0, 100, 0.5))[0])
    y[4 * g, 2] -= 4000.0
    terms = np.zeros((400, 4))
    meta = {"runs": [], "rollout seconds": 0.0, "siblings": siblings, "boards": 100,
            "death": 4000.0, "seed": 0, "config": {"weights": "surface"}}
    np.savez_compressed(path, rows=rows, group=group, y=y, terms=terms, meta=json.dumps(meta))
    return path


def test_end_to_end_the_linear_value_sits_at_the_floor(vc, tmp_path, capsys):
    path = rollouts_file(vc, tmp_path / "sib.npz", siblings=4)
    assert vc.main(["--load", str(path), "--held-out", "0.5"]) == 0
    report = json.loads(capsys.readouterr().out)
    linear = report["values"]["linear"]
    assert report["held-out siblings"] > 100
    assert report["signal (what any value of the board could explain)"] > 10
    assert linear["above the noise floor"] < 0.3 * report[
        "signal (what any value of the board could explain)"]
    won, se = (float(v) for v in linear["points won, second half"].split(" +- "))
    assert won > 4 * se
    assert set(report["values"]) == set(vc.VALUES)
    # counted at the saved pricing, though the report re-prices deaths at 0: the ended
    # future's return is then its points, and the noise the futures' own (20 a future)
    assert report["death"] == 0.0
    assert report["its noise (futures' spread / sqrt(F))"] == pytest.approx(
        20 * (0.75 / 4) ** 0.5, rel=0.15)
    assert report["futures that ended within the window"] == round(1 / 1600, 4)
    assert "points won, second half, choosing by the teacher's evaluation (surface)" in report


def test_a_file_without_siblings_is_refused(vc, tmp_path, capsys):
    path = rollouts_file(vc, tmp_path / "boards.npz", siblings=0)
    with pytest.raises(SystemExit) as e:
        vc.main(["--load", str(path)])
    assert e.value.code == 2
    assert "no sibling rollouts" in capsys.readouterr().err


def test_a_teacher_that_is_not_here_is_named(vc, tmp_path, capsys):
    path = rollouts_file(vc, tmp_path / "sib.npz", siblings=4)
    with pytest.raises(SystemExit) as e:
        vc.main(["--load", str(path), "--weights", str(tmp_path / "gone.json")])
    assert e.value.code == 2
    assert "gone.json is not here (pass --weights)" in capsys.readouterr().err
