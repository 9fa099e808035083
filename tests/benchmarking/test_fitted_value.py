"""benchmarks/fitted_value.py fits the teacher's board terms in points on rollout returns and
writes them as an evaluation:

* the written evaluation values a plan at its points plus the fitted value of its last
  board, every coefficient on its own term (checked against the features, term by term);
* the fit recovers a linear value exactly, and the within-group fit ignores each group's
  level;
* sibling boards are one piece placed different ways on their group's board, with that
  placement's own terms, and boards of one key meet the same futures (a death costs what
  ``--death`` says);
* a refit from saved rollouts (``--save``, ``--load``) is the same fit;
* the chooser's gain is the realised return of the sibling ranked first, against the
  group's mean.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from helpers import NoRegistry, benchmark_script, some_boards

from difftetris_cli.game import engine as T
from difftetris_cli.game import expert as X


@pytest.fixture(scope="module")
def fv():
    with benchmark_script("fitted_value") as mod:
        yield mod


@pytest.fixture(scope="module")
def surface():
    yield X.parse_tetris_weights(Path(X.tetris_weights_file("surface")).read_text())


def test_the_evaluation_is_points_plus_the_fitted_value(fv, surface):
    rng = np.random.default_rng(1)
    coef = rng.normal(size=len(fv.FEATURES))
    params = fv.evaluation(surface, coef, points=2.0)
    boards = some_boards(30)
    low = X.stack_height(boards, surface.well_column) < surface.high_stack
    boards = boards[low]
    pieces = rng.integers(T.N_PIECES, size=boards.shape[0])
    plans = X._Plans.start(boards, pieces)
    w, lo, sw = params.root_arrays(boards)
    got = plans.values(w, lo, params.well_column, np.zeros(boards.shape[0]), sw)
    want = 2.0 * (plans.points + fv.features(plans.rows, params.well_column) @ coef)
    assert np.allclose(got, want)
    assert params.high_stack == surface.high_stack
    assert params.expectimax_plans == surface.expectimax_plans
    # a fitted action value: each placement term on its own coefficient too
    placement = rng.normal(size=len(fv.PLACEMENT_TERMS))
    params = fv.evaluation(surface, coef, points=1.0, placement=placement)
    w, lo, sw = params.root_arrays(boards)
    got = plans.values(w, lo, params.well_column, np.zeros(boards.shape[0]), sw)
    terms = np.column_stack([plans.landing, plans.eroded, plans.points, plans.small])
    want = terms @ placement + fv.features(plans.rows, params.well_column) @ coef
    assert np.allclose(got, want)


def test_the_fit_recovers_a_linear_value(fv):
    rng = np.random.default_rng(2)
    x = rng.normal(size=(400, 5)) * [1, 3, 10, 0.5, 2]
    beta = np.array([1.5, -2.0, 0.3, 4.0, 0.0])
    coef, intercept = fv.fit(x, x @ beta + 7.0, ridge=0.0)
    assert np.allclose(coef, beta) and intercept == pytest.approx(7.0)
    # within groups: each group's own level is removed, the slopes stay
    group = np.repeat(np.arange(100), 4)
    y = x @ beta + rng.normal(size=100)[group] * 50
    coef, _ = fv.fit(fv.within(group, x), fv.within(group, y), ridge=0.0)
    assert np.allclose(coef, beta)


def test_siblings_are_one_piece_placed_different_ways(fv, surface):
    rng = np.random.default_rng(3)
    # random boards, and boards with 1-4 rows full outside the well, where pieces clear lines
    ready = np.zeros((400, T.ROWS), np.int32)
    for i in range(400):
        ready[i, T.ROWS - 1 - i % 4:] = T.FULL_ROW & ~(1 << 9)
    boards = np.concatenate([some_boards(20, seed=4), ready])
    group, sibs, terms = fv.siblings(surface, boards, 4, 40, rng)  # among all placements
    # clears of every kind to check, tetrises among them
    assert terms[:, 3].sum() >= 5 and (terms[:, 2] == T.POINTS[4]).sum() >= 2
    assert group.size > 20 and np.all(np.diff(group) >= 0)
    assert terms.shape == (group.size, len(fv.PLACEMENT_TERMS))
    for g in np.unique(group):
        mine = sibs[group == g]
        assert len({m.tobytes() for m in mine}) == mine.shape[0]  # no repeats
        # every sibling is a placement of one piece: four more cells, or a clear
        before = sum(bin(int(r)).count("1") for r in boards[g])
        for m, t in zip(mine, terms[group == g], strict=True):
            after = sum(bin(int(r)).count("1") for r in m)
            lines = (before + 4 - after) // T.COLS
            assert before + 4 - after == lines * T.COLS
            # the placement's points and small clear are its lines'
            assert t[2] == T.POINTS[lines] and t[3] == (0 < lines < 4)


def test_boards_of_one_key_meet_the_same_futures(fv, surface):
    boards = np.repeat(some_boards(3, seed=5)[2:3], 2, axis=0)
    same = fv.returns(surface, boards, 3, 20, 0, 1000.0, seed=0, keys=np.array([7, 7]))
    assert np.array_equal(same[0], same[1])
    other = fv.returns(surface, boards, 3, 20, 0, 1000.0, seed=0, keys=np.array([7, 8]))
    assert np.array_equal(other[0], same[0]) and not np.array_equal(other[1], same[1])


def test_a_death_costs_the_penalty(fv, surface):
    # a board one row from the top: every future ends at once
    b = np.zeros((1, T.ROWS), np.int32)
    b[0, 1:] = T.FULL_ROW & ~1
    b[0, 2:] = T.FULL_ROW & ~(1 << 5)
    got = fv.returns(surface, b, 2, 10, 0, 1000.0, seed=0, keys=np.array([0]))
    assert np.all(got <= -1000.0 + 60)


def test_the_choice_gain(fv):
    group = np.array([0, 0, 1, 1, 1])
    realised = np.array([10.0, 0.0, 3.0, 6.0, 0.0])
    value = np.array([0.0, 1.0, 5.0, 4.0, 3.0])  # picks 0.0 in group 0 and 3.0 in group 1
    assert fv.choice_gain(group, value, realised) == pytest.approx(((0 - 5) + (3 - 3)) / 2)
    assert fv.choice_gain(group, realised, realised) == pytest.approx(((10 - 5) + (6 - 3)) / 2)


def test_a_refit_from_saved_rollouts_is_the_same_fit(fv, tmp_path, monkeypatch, capsys):
    monkeypatch.setattr(fv, "load", lambda registry, run_id: {"boards": some_boards(40)})
    monkeypatch.setattr(fv, "resolve_run", lambda registry, label: {"run_id": label})
    monkeypatch.setattr(fv, "Registry", NoRegistry)
    common = ["--siblings", "2", "--fit", "action", "--futures", "2", "--length", "5"]
    fv.main(["--db", "x", "--label", "r", "--boards", "12", "--save", str(tmp_path / "d.npz"),
             "--out", str(tmp_path / "a.json"), *common])
    fv.main(["--load", str(tmp_path / "d.npz"), "--out", str(tmp_path / "b.json"), *common])
    a, b = (json.loads((tmp_path / f).read_text()) for f in ("a.json", "b.json"))
    assert a["evaluation"] == b["evaluation"]
    assert a["optimisation"]["fit"] == b["optimisation"]["fit"]
    X.parse_tetris_weights((tmp_path / "a.json").read_text())  # a weights file eval reads


def test_a_refit_reprices_the_deaths(fv, tmp_path, capsys):
    rows = some_boards(40)
    y = np.full((40, 2), 50.0)
    y[3, 1] = 20.0 - 4000.0  # a game that ended after 20 points
    meta = {"runs": ["r"], "rollout seconds": 1.0, "siblings": 0, "boards": 40,
            "death": 4000.0, "seed": 0}
    np.savez_compressed(tmp_path / "d.npz", rows=rows, group=np.arange(40), y=y,
                        terms=np.zeros((40, 4)), meta=json.dumps(meta))
    for death, mean in ((4000.0, (50 * 79 + 20 - 4000) / 80), (0.0, (50 * 79 + 20) / 80)):
        fv.main(["--load", str(tmp_path / "d.npz"), "--death", str(death),
                 "--out", str(tmp_path / "o.json")])
        report = json.loads(capsys.readouterr().out)
        assert report["mean return"] == round(mean, 1) and report["death"] == death


@pytest.mark.filterwarnings("ignore::RuntimeWarning")  # nothing held out: empty means
def test_a_dropped_term_is_left_out_of_the_fit(fv, tmp_path, capsys):
    # returns that depend on misfits too: without it, the fit is the least squares on the
    # other terms (compared by its values, which collinear terms leave unique), and the
    # written evaluation gives misfits weight 0
    rows = some_boards(160, seed=3)
    x = fv.features(rows, 9)
    rng = np.random.default_rng(2)
    y = (x @ rng.normal(size=x.shape[1]))[:, None] + rng.normal(size=(rows.shape[0], 2))
    meta = {"runs": ["r"], "rollout seconds": 1.0, "siblings": 0, "boards": 160,
            "death": 4000.0, "seed": 0}
    np.savez_compressed(tmp_path / "d.npz", rows=rows, group=np.arange(160), y=y,
                        terms=np.zeros((160, 4)), meta=json.dumps(meta))

    def written(name, *drop):
        fv.main(["--load", str(tmp_path / "d.npz"), "--held-out", "0", "--out",
                 str(tmp_path / name), *(a for t in drop for a in ("--drop", t))])
        capsys.readouterr()
        return json.loads((tmp_path / name).read_text())

    out = written("o.json", "misfits")
    ev = out["evaluation"]
    w = np.array([ev["weights"][k] for k in fv.BOARD_TERMS]
                 + [ev["surface_weights"][k] for k in X.SURFACE_TERMS])
    assert ev["surface_weights"]["misfits"] == 0.0
    assert out["optimisation"]["config"]["drop"] == ["misfits"]
    keep = [i for i, k in enumerate(fv.FEATURES) if k != "misfits"]
    coef, _ = fv.fit(x[:, keep], y.mean(axis=1))
    one = np.zeros(rows.shape[0])  # one group: values compared about their mean
    assert fv.within(one, x @ w) == pytest.approx(fv.within(one, x[:, keep] @ coef), abs=1e-6)
    # no term dropped: misfits is weighted, and the config reads as before --drop existed
    out = written("p.json")
    assert out["evaluation"]["surface_weights"]["misfits"] != 0.0
    assert "drop" not in out["optimisation"]["config"]
