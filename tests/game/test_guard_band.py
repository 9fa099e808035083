"""The ``tetris`` evaluation's guard band (a weights file's ``guard``): from ``guard.stack``
rows up to ``high_stack`` the low-stack evaluation is played with the band's weights.

The reference is obvious: on a root in the band, every evaluation entry point (the
teacher's scores, the scores of given proposals, ``plan_values``, the expectimax ply at
depths 1 and 2) must give exactly what the same entry point gives with a band-less
evaluation whose low-stack weights *are* the band's; below the band, what the band-less
low-stack evaluation gives; from ``high_stack`` on, El-Tetris either way."""

from __future__ import annotations

import json
from dataclasses import replace

import numpy as np
import pytest

from difftetris_cli.game import engine as T
from difftetris_cli.game import expert as X
from difftetris_cli.game.score import expectimax_values, plan_values
from difftetris_cli.game.states import realistic_states

from .test_score import two_piece_plans

GUARD, HIGH = 6, 12
CHANGES = {"small_clear": 0.0, "holes": -5.0, "max_height": -8.0, "points": 6.0}
SURFACE_CHANGES = {"ready_rows": 0.0, "bumpiness": -2.0}


def base_params() -> X.TetrisParams:
    p = X.use_tetris_weights(X.tetris_weights_file("surface"))
    X.use_tetris_weights(None)
    return replace(p, high_stack=HIGH)


def guarded_file_text(base: X.TetrisParams) -> str:
    d = base.to_dict()
    d["guard"] = {"stack": GUARD, "weights": CHANGES, "surface_weights": SURFACE_CHANGES}
    return json.dumps({"evaluation": d})


def guarded() -> X.TetrisParams:
    return X.parse_tetris_weights(guarded_file_text(base_params()))


def band_as_low() -> X.TetrisParams:
    """The band-less evaluation whose low-stack weights are the band's."""
    g = guarded()
    return replace(base_params(), weights=g.guard_weights, surface=g.guard_surface)


def states_by_mode():
    """Realistic states, each with its mode under the guarded evaluation."""
    out = []
    for rows, c, n in realistic_states(36, seed=3):
        stack = int(X.stack_height(rows, T.COLS - 1)[0])
        mode = "low" if stack < GUARD else "band" if stack < HIGH else "high"
        out.append((mode, rows, c, n))
    return out


def reference_params(mode: str) -> X.TetrisParams:
    return band_as_low() if mode == "band" else base_params()


def test_the_file_reads_as_the_low_weights_with_the_band_changes():
    g, base = guarded(), base_params()
    assert g.guard_stack == GUARD
    w = dict(zip(X.TETRIS_TERMS, g.guard_weights, strict=True))
    for term, value in zip(X.TETRIS_TERMS, base.weights, strict=True):
        assert w[term] == CHANGES.get(term, value)
    s = dict(zip(X.SURFACE_TERMS, g.guard_surface, strict=True))
    for term, value in zip(X.SURFACE_TERMS, base.surface, strict=True):
        assert s[term] == SURFACE_CHANGES.get(term, value)
    assert X.TetrisParams.from_dict(g.to_dict()) == g  # the written form reads back


def test_the_states_cover_every_mode():
    modes = {m for m, *_ in states_by_mode()}
    assert modes == {"low", "band", "high"}


def test_teacher_scores_are_the_references():
    g = guarded()
    changed = 0
    for mode, rows, c, n in states_by_mode():
        for expectimax in (0, 16):
            got = X.tetris_scores(rows, c, n, 50.0, replace(g, expectimax_plans=expectimax))
            want = X.tetris_scores(rows, c, n, 50.0,
                                   replace(reference_params(mode), expectimax_plans=expectimax))
            np.testing.assert_array_equal(got, want)
            plain = X.tetris_scores(rows, c, n, 50.0,
                                    replace(base_params(), expectimax_plans=expectimax))
            if mode != "band":
                np.testing.assert_array_equal(got, plain)
            else:
                changed += not np.array_equal(got, plain)
    assert changed > 0  # the band's weights are played, not the low ones


def test_scores_among_proposals_are_the_references():
    g = guarded()
    states = states_by_mode()
    rows = np.concatenate([s[1] for s in states])
    pieces = np.array([s[2] for s in states])
    nexts = np.array([s[3] if i % 3 else -1 for i, s in enumerate(states)])
    proposals = np.tile(np.arange(T.N_ACTIONS), (len(states), 1))
    got = X.tetris_scores_among(rows, pieces, nexts, proposals, g, death_penalty=50.0)
    for i, (mode, *_rest) in enumerate(states):
        want = X.tetris_scores_among(rows[i:i + 1], pieces[i:i + 1], nexts[i:i + 1],
                                     proposals[i:i + 1], reference_params(mode), 50.0)
        np.testing.assert_array_equal(got[i:i + 1], want)


@pytest.mark.parametrize("depth", [1, 2])
def test_plan_values_and_the_ply_are_the_references(depth):
    g = guarded()
    for mode, rows, c, n in states_by_mode()[::3]:
        prefix, dead = two_piece_plans(rows, c, n)
        if len(prefix) == 0:
            continue
        ref = reference_params(mode)
        pieces = np.array([c, n])
        np.testing.assert_array_equal(plan_values(rows, prefix, pieces, dead, 50.0, g),
                                      plan_values(rows, prefix, pieces, dead, 50.0, ref))
        np.testing.assert_array_equal(
            expectimax_values(rows, prefix, pieces, dead, 50.0, 4, g, depth=depth),
            expectimax_values(rows, prefix, pieces, dead, 50.0, 4, ref, depth=depth))


def test_a_file_without_a_band_has_none():
    base = base_params()
    assert base.guard_stack == 0 and base.guard_weights == ()
    assert "guard" not in base.to_dict()


@pytest.mark.parametrize("guard, says", [
    ({"stack": HIGH, "weights": {}}, "guard stack"),
    ({"stack": 0, "weights": {}}, "guard stack"),
    ({"stack": GUARD, "weights": {"hole": -3}}, "unknown guard terms"),
    ({"stack": GUARD, "surface_weights": {"ready": 1}}, "unknown guard surface terms"),
    ({"weights": {}}, "KeyError"),
])
def test_a_bad_band_is_refused_in_one_line(guard, says):
    d = base_params().to_dict()
    d["guard"] = guard
    with pytest.raises(ValueError, match=says) as e:
        X.parse_tetris_weights(json.dumps({"evaluation": d}))
    assert "\n" not in str(e.value)


@pytest.mark.parametrize("height, mode", [(GUARD - 1, "low"), (GUARD, "band"),
                                          (HIGH - 1, "band"), (HIGH, "high")])
def test_the_band_runs_from_its_stack_to_below_high_stack(height, mode):
    rows = np.zeros((1, T.ROWS), dtype=np.int32)
    rows[0, T.ROWS - height:] = 1  # column 0 filled to ``height``
    rows[0, T.ROWS - 1] |= 1 << (T.COLS - 1)  # a cell in the well does not count
    g = guarded()
    weights, low, surface = g.root_arrays(rows)
    assert bool(low[0]) == (mode != "high")
    band = mode == "band"
    assert tuple(weights[0]) == (g.guard_weights if band else g.weights)
    assert tuple(surface[0]) == (g.guard_surface if band else g.surface)
