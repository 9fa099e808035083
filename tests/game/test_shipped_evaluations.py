"""The evaluations shipped beside tetris_weights.json (``expert.SHIPPED_TETRIS_WEIGHTS``)
are what their docstring and docs/horizon.md say they are: each name reads as an
evaluation, ``surface-tall`` is ``surface`` with the survival mode from 15 rows, every
other number the same, and ``band`` is ``surface`` below a guard band of 12-13 rows with
El-Tetris from 14 (the band's weights the tuner's final mean, as the file says), and
``fitted`` is the plan's points plus the board terms its file's fit reports, in points,
``surface``'s survival mode and search kept."""

from __future__ import annotations

import json
from dataclasses import replace
from importlib import resources

import numpy as np
import pytest

from difftetris_cli.game import expert as X


@pytest.fixture(autouse=True)
def _shipped_evaluation_after():
    yield
    X.use_tetris_weights(None)


@pytest.mark.parametrize("name", sorted(X.SHIPPED_TETRIS_WEIGHTS))
def test_every_shipped_name_reads_as_an_evaluation(name):
    p = X.use_tetris_weights(name)
    assert p.surface and len(p.weights) == len(X.TETRIS_TERMS)
    assert p != X.use_tetris_weights(None)


def test_surface_tall_is_surface_with_survival_from_15_rows():
    surface = X.use_tetris_weights("surface")
    tall = X.use_tetris_weights("surface-tall")
    assert (surface.high_stack, tall.high_stack) == (13, 15)
    assert replace(tall, high_stack=surface.high_stack) == surface


def test_band_is_surface_below_a_guard_band_of_12_and_13_rows():
    surface = X.use_tetris_weights("surface")
    band = X.use_tetris_weights("band")
    assert (band.guard_stack, band.high_stack) == (12, 14)
    assert band.guard_weights != band.weights and band.guard_surface
    # below the band, every number is surface's
    assert replace(band, high_stack=13, guard_stack=0, guard_weights=(),
                   guard_surface=()) == surface
    # the boards below 12 rows read surface's weights, those of 12 and 13 the band's
    rows = np.zeros((3, 20), np.int32)
    full = (1 << 9) - 1  # columns 0-8, the well empty
    for i, h in enumerate((11, 12, 13)):
        rows[i, 20 - h:] = full
    w, low, _ = band.root_arrays(rows)
    assert low.all()
    assert w[0].tolist() == list(surface.weights)
    assert w[1].tolist() == w[2].tolist() == list(band.guard_weights)


def test_band_file_is_the_tuners_final_mean():
    doc = json.loads(resources.files(X.__package__).joinpath(
        X.SHIPPED_TETRIS_WEIGHTS["band"]).read_text())
    opt = doc["optimisation"]
    mean = opt["history"][-1]["mean"]
    band = X.TetrisParams.from_dict(doc["evaluation"])
    assert opt["terms"][-2:] == ["guard_stack", "high_stack"]
    assert list(band.guard_weights) + list(band.guard_surface) == mean[:-2]
    assert (band.guard_stack, band.high_stack) == (round(mean[-2]), round(mean[-1]))
    assert "--band" in opt["command"] and "--choose mean" in opt["command"]


def _assert_points_plus_its_fit(params, fit):
    """``params`` is the plan's points at 1, no other per-placement term, and every board
    term at the coefficient ``fit`` reports (rounded to 3 places there)."""
    coef = fit["coefficients (points per unit)"]
    w = dict(zip(X.TETRIS_TERMS, params.weights, strict=True))
    assert w["points"] == 1.0
    assert all(w[k] == 0.0 for k in ("landing_height", "eroded_cells", "small_clear"))
    for k in ("row_transitions", "col_transitions", "holes", "wells", "well_cells",
              "max_height"):
        assert w[k] == pytest.approx(coef[k], abs=5e-4)
    for k, v in zip(X.SURFACE_TERMS, params.surface, strict=True):
        assert v == pytest.approx(coef[k], abs=5e-4)
    assert fit["fit"] == "value" and fit["death"] == 0.0


def test_fitted_is_points_plus_the_fitted_board_terms():
    surface = X.use_tetris_weights("surface")
    fitted = X.use_tetris_weights("fitted")
    text = resources.files(X.__package__).joinpath(X.SHIPPED_TETRIS_WEIGHTS["fitted"])
    _assert_points_plus_its_fit(fitted, json.loads(text.read_text())["optimisation"]["fit"])
    assert (fitted.high_stack, fitted.expectimax_plans, fitted.death) == (
        surface.high_stack, surface.expectimax_plans, surface.death)


def test_fitted_fast_is_the_fit_without_the_column_heights_terms():
    # the same rollouts as fitted, refitted with misfits, bumpiness and the height excess
    # left out: their weights are zero, so the search counts its children from their plan
    fitted = json.loads(resources.files(X.__package__).joinpath(
        X.SHIPPED_TETRIS_WEIGHTS["fitted"]).read_text())["optimisation"]
    doc = json.loads(resources.files(X.__package__).joinpath(
        X.SHIPPED_TETRIS_WEIGHTS["fitted-fast"]).read_text())
    fast = X.use_tetris_weights("fitted-fast")
    opt = doc["optimisation"]
    dropped = ("misfits", "bumpiness", "height_excess_sq")
    assert opt["config"]["drop"] == list(dropped)
    assert opt["rollouts"] == fitted["rollouts"]
    surface = dict(zip(X.SURFACE_TERMS, fast.surface, strict=True))
    assert all(surface[k] == 0.0 for k in dropped)
    _assert_points_plus_its_fit(fast, opt["fit"])
