"""The engine's compiled row-mask core (``kernels.valid_masks`` / ``kernels.place_masks``,
behind ``engine.valid_mask_rows``, ``engine.place_rows`` and ``play_step``'s next mask)
against the numpy code it replaced, kept here as the slow, obvious reference, and against
the per-cell rules of tests/reference.py. Integer work only, so equal means equal."""

from __future__ import annotations

import numpy as np
import pytest
import reference as ref

from difftetris_cli.game import engine as T
from difftetris_cli.game import kernels as K

_OFFSETS = np.arange(T.ROWS + 1)[:, None] + np.arange(4)[None, :]


def numpy_valid_mask(rows, pieces):
    """The engine's numpy ``valid_mask_rows`` before it was compiled."""
    shapes = T.PIECE_ROWS[np.asarray(pieces, dtype=np.int64)]  # (B, 40, 4)
    collide = np.any(shapes & rows[:, None, :4], axis=-1)
    return T.STATIC_FEASIBLE[pieces] & ~collide


def numpy_place(rows, pieces, actions):
    """The engine's numpy ``place_rows`` before it was compiled: every 4-row window of the
    padded board, the first colliding one, lock, then the full rows moved out."""
    b = rows.shape[0]
    shapes = T.PIECE_ROWS[pieces, actions]
    padded = np.concatenate([rows, np.full((b, 4), T.FULL_ROW, dtype=rows.dtype)], axis=1)
    collide = np.any(padded[:, _OFFSETS] & shapes[:, None, :], axis=-1)
    collide[:, T.ROWS] = True
    landing = np.argmax(collide[:, 1:], axis=1)
    for i in range(4):
        padded[np.arange(b), landing + i] |= shapes[:, i]
    out = padded[:, :T.ROWS]
    full = out == T.FULL_ROW
    lines = full.sum(axis=1)
    order = np.argsort(~full, axis=1, kind="stable")
    out = np.take_along_axis(out, order, axis=1)
    out[np.arange(T.ROWS)[None, :] < lines[:, None]] = 0
    return out, lines.astype(np.int64), out[:, 0] != 0


def _cases(seed: int, n: int = 60):
    """Every feasible (piece, action) on ``n`` boards of random play (20-80 placements, so
    high stacks too; half of them with an open well down to three rows full but for it, so
    lines clear), each with a random next piece."""
    rng = np.random.default_rng(seed)
    rows = np.concatenate([T.pack_rows(ref.random_play_board(seed * 1000 + i,
                                                             int(rng.integers(20, 80)))[None])
                           for i in range(n)])
    short = rng.random(n) < 0.5  # an open well down to three rows full but for it
    well = (1 << rng.integers(0, T.COLS, (short.sum(), 1))).astype(np.int32)
    rows[short] &= ~well
    rows[short, -3:] = T.FULL_ROW ^ well
    board, piece = np.meshgrid(np.arange(n), np.arange(T.N_PIECES), indexing="ij")
    board, piece = board.ravel(), piece.ravel()
    which, actions = np.nonzero(numpy_valid_mask(rows[board], piece))
    return (rows[board[which]], piece[which], actions,
            rng.integers(0, T.N_PIECES, which.size))


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_masks_equal_the_numpy_masks(seed):
    rows, pieces, _, _ = _cases(seed)
    for p in range(T.N_PIECES):  # every piece on every board, not only the drawn one
        every = np.full(rows.shape[0], p)
        np.testing.assert_array_equal(T.valid_mask_rows(rows, every),
                                      numpy_valid_mask(rows, every))


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_placements_equal_the_numpy_placements(seed):
    rows, pieces, actions, _ = _cases(seed)
    got, want = T.place_rows(rows, pieces, actions), numpy_place(rows, pieces, actions)
    assert (want[1] > 0).sum() > 20 and want[2].sum() > 3  # clears and top-outs occur
    for g, w in zip(got, want, strict=True):
        np.testing.assert_array_equal(g, w)
    assert got[0].dtype == rows.dtype


def test_placements_and_masks_equal_the_per_cell_rules():
    rows, pieces, actions, nexts = _cases(3, 6)
    new, lines, over, nmask = K.place_masks(rows, pieces, actions, nexts, True)
    for i in range(rows.shape[0]):
        board = ref.to_lists(T.unpack_rows(rows[i]))
        after, cleared, row0 = ref.place(board, int(pieces[i]), int(actions[i]))
        np.testing.assert_array_equal(T.unpack_rows(new[i]), ref.to_array(after))
        assert lines[i] == cleared
        valid = ref.valid_actions(after, int(nexts[i]))
        np.testing.assert_array_equal(nmask[i], valid)
        assert over[i] == (row0 or not any(valid))


def test_the_next_mask_ends_games_as_play_step_did():
    rows, pieces, actions, nexts = _cases(4, 200)
    rows, pieces, actions = (np.repeat(x, T.N_PIECES, axis=0) for x in (rows, pieces, actions))
    nexts = np.tile(np.arange(T.N_PIECES), rows.shape[0] // T.N_PIECES)  # every next piece
    step = T.play_step(rows, pieces, actions, nexts)
    new, lines, row0 = numpy_place(rows, pieces, actions)
    nmask = numpy_valid_mask(new, nexts)
    np.testing.assert_array_equal(step.rows, new)
    np.testing.assert_array_equal(step.next_mask, nmask)
    np.testing.assert_array_equal(step.game_over, row0 | ~nmask.any(axis=1))
    assert (row0 != step.game_over).any()  # some game ends by the next piece's mask only
    # the timed path (separate placement and mask) gives the same step
    class Stages:
        def stage(self, name):
            import contextlib
            return contextlib.nullcontext()
    timed = T.play_step(rows, pieces, actions, nexts, timer=Stages())
    for a, b in [(timed.rows, step.rows), (timed.next_mask, step.next_mask),
                 (timed.game_over, step.game_over), (timed.lines, step.lines)]:
        np.testing.assert_array_equal(a, b)


def test_row_types_layouts_and_empty_batches():
    rows, pieces, actions, nexts = _cases(5, 60)
    want = numpy_place(rows, pieces, actions)
    wide = rows.astype(np.int64)
    got = T.place_rows(wide, pieces, actions)
    assert got[0].dtype == np.int64
    np.testing.assert_array_equal(got[0], want[0])
    strided = np.repeat(rows, 2, axis=0)[::2]  # a non-contiguous view
    np.testing.assert_array_equal(T.place_rows(strided, pieces, actions)[0], want[0])
    np.testing.assert_array_equal(T.valid_mask_rows(strided, nexts),
                                  numpy_valid_mask(rows, nexts))
    none = T.place_rows(rows[:0], pieces[:0], actions[:0])
    assert none[0].shape == (0, T.ROWS) and none[1].shape == (0,)
    assert T.valid_mask_rows(rows[:0], pieces[:0]).shape == (0, T.N_ACTIONS)
    before = rows.copy()
    T.play_step(rows, pieces, actions, nexts)
    np.testing.assert_array_equal(rows, before)  # inputs are never written


def test_a_full_row_already_on_the_board_clears_as_numpy_cleared_it():
    """Off the rules' path (a board in play never holds a full row), the kernels still do
    what the numpy code did: such a row clears with the placement's own."""
    rows, pieces, actions, _ = _cases(7, 30)
    rng = np.random.default_rng(7)
    rows = rows.copy()
    rows[np.arange(rows.shape[0]), rng.integers(8, T.ROWS, rows.shape[0])] = T.FULL_ROW
    ok = numpy_valid_mask(rows, pieces)[np.arange(pieces.size), actions]
    rows, pieces, actions = rows[ok], pieces[ok], actions[ok]
    want = numpy_place(rows, pieces, actions)
    assert (want[1] >= 2).any()  # the placement's own lines clear beside the full row
    for g, w in zip(T.place_rows(rows, pieces, actions), want, strict=True):
        np.testing.assert_array_equal(g, w)
