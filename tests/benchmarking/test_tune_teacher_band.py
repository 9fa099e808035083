"""benchmarks/tune_teacher.py plays each game by its own evaluation, a guard band's weights
on the roots in the band (``TetrisParams.root_arrays``, as ``eval`` reads them):

* every root of a lock-step batch gets the weights its own evaluation gives that board, so
  evaluations of a population do not leak into each other's games;
* a population played together plays each evaluation's games exactly as it plays alone;
* a ``--band`` vector is ``--start``'s low-stack evaluation with the vector's band.
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
from helpers import benchmark_script

from difftetris_cli.game import expert as X


@pytest.fixture(scope="module")
def tt():
    with benchmark_script("tune_teacher") as mod:
        yield mod


@pytest.fixture(autouse=True)
def _shipped_evaluation_after():
    yield
    X.use_tetris_weights(None)


def stacks(heights):
    """Boards whose nine columns outside the well stand at ``heights`` rows, full."""
    rows = np.zeros((len(heights), 20), np.int32)
    for i, h in enumerate(heights):
        rows[i, 20 - h:] = (1 << 9) - 1
    return rows


def test_each_root_reads_its_own_games_evaluation(tt):
    surface = X.use_tetris_weights("surface")
    band = X.use_tetris_weights("band")
    heights = [5, 12, 13, 5, 12, 13, 14]
    owner = np.array([0, 0, 0, 1, 1, 1, 1])
    rows = stacks(heights)
    w, sw = tt._root_weights([surface, band], owner, rows)
    gw, _, gs = band.root_arrays(rows[3:])
    assert np.array_equal(w[3:], gw) and np.array_equal(sw[3:], gs)
    # the surface games, 12 and 13 rows included, keep surface's weights
    assert (w[:3] == np.array(surface.weights)).all()
    assert (sw[:3] == np.array(surface.surface)).all()
    # and in the band's games, 12 and 13 rows are the band's, 5 rows surface's
    assert (w[4:6] == np.array(band.guard_weights)).all()
    assert (w[3] == np.array(surface.weights)).all()


def test_a_population_plays_each_evaluation_as_it_plays_alone(tt):
    surface = X.use_tetris_weights("surface")
    other = replace(surface, weights=tuple(x * (1.5 if i == 4 else 1.0)
                                           for i, x in enumerate(surface.weights)))
    seeds = [(3, 0), (3, 1)]
    both = tt.play_lockstep([surface, other], seeds, 120, 16)
    for j, p in enumerate((surface, other)):
        alone = tt.play_lockstep([p], seeds, 120, 16)
        for k in both:
            assert np.array_equal(both[k][j], alone[k][0]), k
    # the two evaluations do play differently somewhere (else the check above is empty)
    assert not np.array_equal(both["score"][0], both["score"][1])


def test_a_band_vector_is_the_start_with_its_band(tt):
    start = X.use_tetris_weights("surface")
    d = start.to_dict()
    v = tt.to_vector(d, band=True)
    names = tt.terms(False, band=True)
    assert names[-2:] == ["guard_stack", "high_stack"] and len(v) == len(names)
    v[names.index("g.small_clear")] = 0.0
    v[names.index("guard_stack")], v[names.index("high_stack")] = 12.4, 15.0
    p = tt.to_params(tt.clip_high_stack(v, band=True), start.death, 16, start)
    assert (p.guard_stack, p.high_stack) == (12, 15)
    assert p.weights == start.weights and p.surface == start.surface
    assert p.guard_weights[X.TETRIS_TERMS.index("small_clear")] == 0.0
    # the band is at least one row: high_stack is pushed above its first row
    v[names.index("high_stack")] = 9.0
    assert tt.clip_high_stack(v, band=True)[-1] == 13.0
