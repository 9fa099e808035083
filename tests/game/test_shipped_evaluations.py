"""The evaluations shipped beside tetris_weights.json (``expert.SHIPPED_TETRIS_WEIGHTS``)
are what their docstring and docs/horizon.md say they are: each name reads as an
evaluation, and ``surface-tall`` is ``surface`` with the survival mode from 15 rows, every
other number the same."""

from __future__ import annotations

from dataclasses import replace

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
