"""The ``tetris`` evaluation's mode switch: the stack height it reads leaves the well column
out, and El-Tetris plays from exactly ``high_stack`` rows. Boards are built so that each
rule decides: the well column the tallest one, and stacks at the switch and one row below
it; the scores are the per-cell reference's (``test_expert_tetris``)."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
import reference as ref

from difftetris_cli.game import engine as T
from difftetris_cli.game import expert as X
from difftetris_cli.game.score import plan_values

from .test_expert_tetris import assert_scores, ref_scores, ref_stack

WELL = X.tetris_params().well_column
HIGH = X.tetris_params().high_stack


def stack(height: int, well: int = 0) -> np.ndarray:
    """``height`` garbage rows outside the well (one gap each, in column ``gap``, so none
    is full) and ``well`` filled cells at the bottom of the well column."""
    board = np.zeros((20, 10), dtype=bool)
    board[20 - height:, :] = True
    board[20 - height:, WELL] = False
    for k, row in enumerate(range(20 - height, 20)):
        board[row, k % 3] = False
    board[20 - well:, WELL] = True
    return board


def low_mode(board: np.ndarray, params: X.TetrisParams) -> bool:
    """Does the teacher play the low-stack evaluation here? The two modes' scores on the
    board differ (checked by the callers), so the scores say which one it played."""
    rows = T.pack_rows(board[None])
    got = X.tetris_scores(rows, 2, 5, 100.0, params)
    as_low = X.tetris_scores(rows, 2, 5, 100.0, replace(params, high_stack=T.ROWS + 1))
    as_high = X.tetris_scores(rows, 2, 5, 100.0, replace(params, high_stack=0))
    assert not np.array_equal(as_low, as_high)
    assert np.array_equal(got, as_low) or np.array_equal(got, as_high)
    return bool(np.array_equal(got, as_low))


@pytest.mark.parametrize("height,well", [(3, 12), (0, 5), (6, 19), (10, 10)])
def test_the_stack_height_leaves_the_well_column_out(height, well):
    """The well column as tall as, or taller than, every other column: the height is the
    tallest of the other nine (the reference counts column by column)."""
    board = stack(height, well)
    lists = ref.to_lists(board)
    assert ref.column_heights(lists)[WELL] >= max(ref.column_heights(lists)[:WELL])
    assert X.stack_height(T.pack_rows(board[None]), WELL)[0] == ref_stack(lists, WELL) == height
    other = (WELL + 4) % 10  # the well elsewhere: column 9 now counts
    assert X.stack_height(T.pack_rows(board[None]), other)[0] == ref_stack(lists, other)


def test_a_full_well_on_a_low_stack_does_not_switch_to_eltetris():
    """Four rows of stack and a well column filled to row 2: the teacher stays in the
    low-stack mode, as the reference search does."""
    board = stack(4, 18)
    params = replace(X.tetris_params(), expectimax_plans=0)
    assert ref_stack(ref.to_lists(board)) == 4 < HIGH <= 18
    assert low_mode(board, params)
    got = X.tetris_scores(T.pack_rows(board[None]), 2, 5, 100.0, params)
    assert_scores(got, ref_scores(ref.to_lists(board), 2, 5, params, params.death + 100.0))


@pytest.mark.parametrize("height,low", [(HIGH - 1, True), (HIGH, False), (HIGH + 1, False)])
def test_eltetris_plays_from_exactly_high_stack_rows(height, low):
    """``high_stack`` rows of stack outside the well: El-Tetris; one row fewer: the
    low-stack weights. The teacher's scores are the reference's, and so is the plan value
    ``score.plan_values`` gives (the same switch)."""
    params = X.tetris_params()
    board = stack(height)
    lists = ref.to_lists(board)
    assert ref_stack(lists) == height
    assert low_mode(board, params) is low
    rows = T.pack_rows(board[None])
    got = X.tetris_scores(rows, 2, 5, 100.0, replace(params, expectimax_plans=0))
    want = ref_scores(lists, 2, 5, params, params.death + 100.0)
    assert_scores(got, want)
    a1 = int(np.argmax(got))
    b1 = T.place_rows(rows, np.array([2]), np.array([a1]))[0]
    a2 = int(np.flatnonzero(T.valid_mask_rows(b1, np.array([5]))[0])[0])
    one = plan_values(rows, np.array([[a1, a2]]), np.array([2, 5]), np.array([False]), 100.0,
                      params)
    as_low = plan_values(rows, np.array([[a1, a2]]), np.array([2, 5]), np.array([False]),
                         100.0, replace(params, high_stack=T.ROWS + 1))
    as_high = plan_values(rows, np.array([[a1, a2]]), np.array([2, 5]), np.array([False]),
                          100.0, replace(params, high_stack=0))
    assert as_low[0] != as_high[0]
    assert one[0] == (as_low[0] if low else as_high[0])
