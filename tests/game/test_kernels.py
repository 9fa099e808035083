"""The compiled kernels (``game.kernels``) against the engine's rules, the per-cell
references of tests/reference.py and the numpy arithmetic they stand in for, bit for bit.

The boards are random play with random holes punched in (so covered wells, holes and
high stacks all occur), and every well column, including 1 and 8, where the bare well
column beside a wall makes a well in every empty row."""

from __future__ import annotations

import numpy as np
import pytest
import reference as ref

from difftetris_cli.game import engine as T
from difftetris_cli.game import expert as X
from difftetris_cli.game import kernels as K


def _boards(seed: int, n: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    out = []
    for i in range(n):
        rows = T.pack_rows(ref.random_play_board(seed * 1000 + i, int(rng.integers(0, 70)))[None])
        if rng.random() < 0.5:  # punch holes below the spawn rows, fill some cells
            flip = np.where(rng.random(T.ROWS) < 0.15, rng.integers(0, 1 << T.COLS, T.ROWS), 0)
            rows[0] ^= flip.astype(np.int32)
            rows[0, :4] = np.where(rng.random(4) < 0.2, rows[0, :4], 0)
        if rng.random() < 0.4:  # the bottom rows full but for one column: lines clear
            k = int(rng.integers(1, 6))
            gap = 1 << int(rng.integers(T.COLS)) if rng.random() < 0.7 else 1 << 9
            rows[0, T.ROWS - k:] = T.FULL_ROW ^ gap
            rows[0, : T.ROWS - k] = np.where(np.arange(T.ROWS - k) < T.ROWS - k - 6, 0,
                                             rows[0, k:T.ROWS] & ~gap)
        rows[0][rows[0] == T.FULL_ROW] ^= 1 << int(rng.integers(T.COLS))  # no full row
        out.append(rows[0])
    return np.array(out, dtype=np.int32)


BOARDS = _boards(7, 200)


def test_expand_is_the_engines_placements_in_mask_order():
    rng = np.random.default_rng(1)
    pieces = rng.integers(0, T.N_PIECES, BOARDS.shape[0])
    over = rng.random(BOARDS.shape[0]) < 0.1
    parent, action, after, lines, dead, lh, er = K.expand(BOARDS, pieces, over)
    i, a = np.nonzero(T.valid_mask_rows(BOARDS, pieces) & ~over[:, None])
    np.testing.assert_array_equal(parent, i)
    np.testing.assert_array_equal(action, a)
    rows, want_lines, want_over = T.place_rows(BOARDS[i], pieces[i], a)
    np.testing.assert_array_equal(after, rows)
    np.testing.assert_array_equal(lines, want_lines)
    np.testing.assert_array_equal(dead, want_over)
    y = T.landing_rows(BOARDS[i], pieces[i], a)
    np.testing.assert_array_equal(lh, T.ROWS - y - (T.PIECE_HEIGHTS[pieces[i], a] - 1) / 2.0)
    assert (lines > 0).sum() > 10 and dead.any()
    # the kernel's ``place`` is the same placement, one given action per board
    got = K.place(BOARDS[i], pieces[i], a)
    for g, w in zip(got, (after, lines, dead, lh, er), strict=True):
        np.testing.assert_array_equal(g, w)


def test_eroded_cells_match_the_per_cell_rule():
    rng = np.random.default_rng(2)
    checked = 0
    for b in BOARDS[:60]:
        board = ref.to_lists(T.unpack_rows(b[None])[0])
        piece = int(rng.integers(T.N_PIECES))
        feas = np.flatnonzero(T.valid_mask_rows(b[None], np.array([piece]))[0])
        if feas.size == 0:
            continue
        _, action, _, lines, _, lh, er = K.expand(b[None], np.array([piece]),
                                                  np.zeros(1, bool))
        for a, n_lines, h, e in zip(action, lines, lh, er, strict=True):
            assert e == ref.eroded_cells(board, piece, int(a))
            assert h == ref.landing_height(board, piece, int(a))
            checked += int(n_lines > 0)
    assert checked > 5


@pytest.mark.parametrize("well", range(T.COLS))
def test_tetris_features_match_the_per_cell_reference(well):
    got = K.tetris_features(BOARDS, well)
    for b, g in zip(BOARDS[::3], got[::3], strict=True):
        assert g.tolist() == ref.tetris_board_features(ref.to_lists(T.unpack_rows(b[None])[0]),
                                                       well)


def test_eltetris_features_match_the_per_cell_reference():
    got = K.eltetris_features(BOARDS)
    for b, g in zip(BOARDS, got, strict=True):
        f = ref.eltetris_board_features(ref.to_lists(T.unpack_rows(b[None])[0]))
        assert g.tolist() == [f["row_transitions"], f["col_transitions"], f["holes"],
                              f["wells"]]


def test_children_best_is_the_max_of_the_numpy_values_bit_for_bit():
    """The fused ply equals ``values`` of the built children (numpy's pairwise row sum,
    El-Tetris left to right) reduced by max: the same float64 bits, both modes, per-root
    weights, dead children charged, plans over and plans with no child."""
    rng = np.random.default_rng(3)
    n_roots = BOARDS.shape[0]
    roots = X._Plans.start(BOARDS, rng.integers(0, T.N_PIECES, n_roots))
    keep = rng.choice(roots.root.size, 400, replace=False)
    plans = roots.take(keep)
    plans.over = rng.random(keep.size) < 0.05
    pieces = rng.integers(0, T.N_PIECES, keep.size)
    weights = np.array(X.tetris_params().weights) * rng.uniform(0.3, 3.0, (n_roots, 10))
    low = rng.random(n_roots) < 0.6
    death = rng.uniform(100, 20000, n_roots)
    for well in (9, 1):
        got = plans.children_best(pieces, weights, low, well, death)
        i, child = plans.children(pieces)
        want = X._group_max(i, child.values(weights, low, well, death), keep.size)
        assert got.tobytes() == want.tobytes()
        assert np.isinf(got).any() and np.isfinite(got).sum() > 300
        assert low[plans.root[np.isfinite(got)]].any() and (~low[plans.root]).any()


def test_the_compiled_ply_has_no_fused_multiply_add():
    """A fused multiply-add rounds once where numpy rounds twice: the values would then
    depend on whether the CPU has FMA. numba leaves LLVM's contraction off; this checks
    the machine code of an uncached compile (cached code cannot be inspected)."""
    from numba import njit

    own = {k: v for k, v in K.children_best.targetoptions.items() if k != "nopython"}
    f = njit(**own)(K.children_best.py_func)  # the kernel's own options, uncached
    z = np.zeros(2)
    f(np.zeros((2, T.ROWS), np.int32), np.zeros(2, np.int64), np.zeros(2, bool), z, z, z,
      np.zeros(2, bool), np.zeros(2, np.int64), np.ones((1, 10)), np.ones(1, bool),
      np.ones(1), 9, np.ones(6), np.ones((1, 6)), np.ones(1, bool))
    (sig,) = f.signatures
    asm = f.inspect_asm(sig)
    assert "vmulsd" in asm or "mulsd" in asm  # the products are there, as scalar ops
    assert not any(op in asm for op in ("vfmadd", "vfmsub", "vfnmadd", "vfnmsub"))


def test_the_search_helpers_count_no_references():
    """``_child`` runs once per child of the search (36,000 times a decision at H = 4).
    Compiled with numba's runtime it increments and decrements its 9 array arguments'
    reference counts on every call (atomic operations, most of the search's time on a
    Zen 5: docs/speed.md); ``kernels._leaf`` compiles it without. The machine code of an
    uncached compile with its own options must call neither, and the same function
    compiled with the runtime does (so the check can see them)."""
    from numba import njit

    def asm_of(options):
        f = njit(**options)(K._child.py_func)
        board = np.zeros(T.ROWS, dtype=np.int64)
        scratch = [np.zeros(n, dtype=np.int64) for n in (T.ROWS + 1, T.ROWS, T.COLS, T.COLS,
                                                         T.COLS, 8, 9, 4)]
        f(board, 0, 0, 9, *scratch)
        (sig,) = f.signatures
        return f.inspect_asm(sig)

    own = {k: v for k, v in K._child.targetoptions.items() if k not in ("nopython", "cache")}
    assert "NRT_incref" not in asm_of(own) and "NRT_decref" not in asm_of(own)
    with_runtime = asm_of({k: v for k, v in own.items() if k != "_nrt"})
    assert "NRT_incref" in with_runtime and "NRT_decref" in with_runtime


def _edge_boards(well: int) -> np.ndarray:
    """Boards at the kernels' loop bounds: empty; the stack's first row holding the well
    cell; a tower in the well column only; the well's run down to the floor under a full
    stack; one cell in row 0; rows ready for a tetris right under an empty top."""
    bit, outside = 1 << well, T.FULL_ROW & ~(1 << well)
    out = np.zeros((7, T.ROWS), dtype=np.int32)
    out[1, 12:] = outside
    out[1, 12] |= bit  # the first filled row holds the well cell: the run is empty
    out[2, 5:] = bit  # a tower in the well
    out[3, 1:] = outside  # a full stack, the well open to the floor
    out[4, 0] = 1 << ((well + 3) % T.COLS)  # one cell in row 0
    out[5, 16:] = outside  # four rows ready
    out[6, 16:] = outside
    out[6, 15] = bit | 1 << ((well + 5) % T.COLS)  # ... under a covered well cell
    return out


@pytest.mark.parametrize("well", range(T.COLS))
def test_features_at_the_loops_bounds_match_the_per_cell_reference(well):
    edges = _edge_boards(well)
    for b, s, t in zip(edges, K.surface_features(edges, well), K.tetris_features(edges, well),
                       strict=True):
        board = ref.to_lists(T.unpack_rows(b[None])[0])
        assert s.tolist() == ref.surface_features(board, well)
        assert t.tolist() == ref.tetris_board_features(board, well)


@pytest.mark.parametrize("well", [9, 0, 4])
def test_surface_features_match_the_per_cell_reference(well):
    got = K.surface_features(BOARDS, well)
    for b, g in zip(BOARDS, got, strict=True):
        assert g.tolist() == ref.surface_features(ref.to_lists(T.unpack_rows(b[None])[0]), well)
    assert len({tuple(g) for g in got[:, [0, 3, 5]]}) > 10  # the terms vary
    assert (got[:, 0] > 0).any() and (got[:, 3] > 0).any() and (got[:, 5] >= 4).any()


def test_children_best_with_surface_terms_is_the_numpy_values_bit_for_bit():
    """Surface weights on some roots: the fused ply adds their terms after the ten-term sum,
    as ``values`` does; roots with all-zero surface weights keep the plain values."""
    rng = np.random.default_rng(4)
    n_roots = BOARDS.shape[0]
    roots = X._Plans.start(BOARDS, rng.integers(0, T.N_PIECES, n_roots))
    plans = roots.take(rng.choice(roots.root.size, 400, replace=False))
    pieces = rng.integers(0, T.N_PIECES, plans.root.size)
    weights = np.array(X.tetris_params().weights) * rng.uniform(0.3, 3.0, (n_roots, 10))
    low = rng.random(n_roots) < 0.8
    death = rng.uniform(100, 20000, n_roots)
    surface = rng.normal(0, 5, (n_roots, 6)) * (rng.random((n_roots, 1)) < 0.7)
    got = plans.children_best(pieces, weights, low, 9, death, surface)
    i, child = plans.children(pieces)
    want = X._group_max(i, child.values(weights, low, 9, death, surface), plans.root.size)
    assert got.tobytes() == want.tobytes()
    plain = plans.children_best(pieces, weights, low, 9, death)
    off = ~(surface != 0).any(axis=1)[plans.root]
    on = ~off & low[plans.root] & np.isfinite(plain)
    assert plain[off].tobytes() == got[off].tobytes() and (plain[on] != got[on]).mean() > 0.5


def test_surface_values_are_every_weighted_term_bit_for_bit():
    """``expert.surface_values`` (``kernels.surface_weighted``, which skips the terms of zero
    weight) against the sum of all six features times their weights, left to right, in
    numpy: every subset of terms weighted somewhere, zeros of both signs."""
    rng = np.random.default_rng(12)
    boards = np.concatenate([BOARDS, T.place_rows(BOARDS, rng.integers(0, 7, BOARDS.shape[0]),
                                                  rng.integers(0, 10, BOARDS.shape[0]))[0]])
    keep = rng.random((boards.shape[0], 6)) < 0.5
    zeros = np.where(rng.random((boards.shape[0], 6)) < 0.5, -0.0, 0.0)
    surface = np.where(keep, rng.normal(0, 5, (boards.shape[0], 6)), zeros)
    f = K.surface_features(boards, 9).astype(np.float64)
    want = f[:, 0] * surface[:, 0]
    for k in range(1, 6):
        want = want + f[:, k] * surface[:, k]
    got = X.surface_values(boards, 9, surface)
    assert got.tobytes() == want.tobytes()
    assert len(set(got.tolist())) > boards.shape[0] // 2  # the terms vary


def test_children_best_skips_only_terms_of_zero_weight():
    """``_surface_value`` computes a term only where its weight is not zero: each root here
    weights a different subset of the six (one term alone, all but one, none; some zeros
    negative), and the fused ply must still be ``values`` (which computes every term) bit
    for bit."""
    rng = np.random.default_rng(11)
    n_roots = BOARDS.shape[0]
    roots = X._Plans.start(BOARDS, rng.integers(0, T.N_PIECES, n_roots))
    plans = roots.take(rng.choice(roots.root.size, 400, replace=False))
    pieces = rng.integers(0, T.N_PIECES, plans.root.size)
    weights = np.repeat(np.array([X.tetris_params().weights]), n_roots, axis=0)
    low = np.ones(n_roots, dtype=bool)
    death = np.full(n_roots, 1.0e4)
    masks = [np.eye(6, dtype=bool)[k % 6] for k in range(6)]  # one term alone
    masks += [~np.eye(6, dtype=bool)[k % 6] for k in range(6)]  # all but one
    surface = np.zeros((n_roots, 6))
    for g in range(n_roots):
        keep = masks[g % len(masks)]
        surface[g] = np.where(keep, rng.normal(0, 5, 6), -0.0 if g % 2 else 0.0)
    got = plans.children_best(pieces, weights, low, 9, death, surface)
    i, child = plans.children(pieces)
    want = X._group_max(i, child.values(weights, low, 9, death, surface), plans.root.size)
    assert got.tobytes() == want.tobytes()
    plain = plans.children_best(pieces, weights, low, 9, death)
    finite = np.isfinite(plain)
    assert (plain[finite] != got[finite]).mean() > 0.5
    for k in range(5):  # each term alone moves some values (ready rows alone: too few roots)
        roots_k = np.flatnonzero((surface[:, k] != 0) & ((surface != 0).sum(axis=1) == 1))
        on = np.isin(plans.root, roots_k) & np.isfinite(plain)
        assert on.any() and (plain[on] != got[on]).any(), k


def test_children_best_of_one_board_asked_in_a_row_is_the_numpy_values():
    """The ply asks each board for its children of the 7 pieces in a row, and the scan
    reuses a plan's board figures for the next plan when its board and root are the same.
    Here each board comes 7 times in a row under one root, then 7 times under a second
    root whose stack mode or surface weights differ (so whether its children are counted
    from the board's figures differs too), then under that root 7 times the same board but
    for one cell, one plan of each run over: every value must be ``values``' bit for bit."""
    rng = np.random.default_rng(13)
    base = BOARDS[:60]
    twin = base.copy()
    twin[:, -1] ^= 1 << 3  # each board followed by itself less or plus one cell
    twin[twin == T.FULL_ROW] ^= 1 << 4  # never a full row
    n_b, n_roots = base.shape[0], 2 * base.shape[0]
    # per board b, 7 plans each: b under root b, b under root n_b + b, then under that
    # root the board one cell off; one plan of each run over
    root = np.repeat(np.stack([np.arange(n_b), np.arange(n_b) + n_b,
                               np.arange(n_b) + n_b], axis=1).ravel(), T.N_PIECES)
    n = root.size
    rows = np.repeat(np.stack([base, base, twin], axis=1).reshape(-1, T.ROWS), T.N_PIECES,
                     axis=0)
    plans = X._Plans(root, np.zeros(n, dtype=np.int64), rows,
                     rng.uniform(0, 30, n), rng.integers(0, 9, n).astype(float),
                     rng.integers(0, 70, n).astype(float), rng.random(n) < 0.2,
                     np.arange(n) % T.N_PIECES == 3)
    pieces = np.tile(np.arange(T.N_PIECES), plans.root.size // T.N_PIECES)
    weights = np.array(X.tetris_params().weights) * rng.uniform(0.3, 3.0, (n_roots, 10))
    low = np.ones(n_roots, dtype=bool)
    low[n_b:][rng.random(n_b) < 0.4] = False  # the second root's stack high
    surface = np.zeros((n_roots, 6))
    column = rng.random(n_roots) < 0.3  # a column term weighted: no child counted
    surface[column, 1] = rng.normal(0, 3, column.sum())
    surface[:, 5] = rng.normal(0, 3, n_roots)
    death = rng.uniform(100, 20000, n_roots)
    got = plans.children_best(pieces, weights, low, 9, death, surface)
    i, child = plans.children(pieces)
    want = X._group_max(i, child.values(weights, low, 9, death, surface), plans.root.size)
    assert got.tobytes() == want.tobytes()
    alive = np.isfinite(got)
    assert alive.sum() > plans.root.size // 2
    assert (low[plans.root] & ~column[plans.root] & alive).any()  # counted children here
    assert ((~low[plans.root] | column[plans.root]) & alive).any()  # and placed ones


def test_surface_weights_round_trip_and_the_shipped_file_has_none():
    p = X.tetris_params()
    assert p.surface == () and "surface_weights" not in p.to_dict()
    q = X.TetrisParams.from_dict(p.to_dict() | {"surface_weights": {"misfits": -3.0}})
    assert q.surface == (-3.0, 0.0, 0.0, 0.0, 0.0, 0.0)
    assert X.TetrisParams.from_dict(q.to_dict()) == q
    with pytest.raises(KeyError):
        X.TetrisParams.from_dict(p.to_dict() | {"surface_weights": {"misfit": -3.0}})


# ---------------------------------------------------------------- children counted from the plan
# ``kernels._parent`` and ``kernels._child`` (the expectimax ply's inner loop) against the
# plain way: the drop, lock and clear of ``_place``, then ``_tetris_features`` and
# ``_well_terms`` of the board it makes (both checked above against the per-cell rules).
# Every feasible placement of every piece on the boards above and the edge boards, every
# well column: where the count applies it must give the same integers, landing row and
# row-0 rule, and it may decline only where a line clears or the board has cells in the
# spawn rows (a piece may pass under such an overhang, where the column tops give no
# landing row).


def _plain(board: np.ndarray, piece: int, action: int, well: int):
    out = np.empty(T.ROWS, dtype=np.int64)
    lines, y, _ = K._place(board, piece, action, out)
    f = np.empty(6, dtype=np.int64)
    K._tetris_features(out, well, f, np.empty(T.ROWS, dtype=np.int64))
    s = np.zeros(6, dtype=np.int64)
    K._well_terms(out, well, s)
    return lines, y, out[0] != 0, f.tolist() + s[3:].tolist()


@pytest.mark.parametrize("well", range(T.COLS))
def test_children_counted_from_the_plan_are_the_plain_counts(well):
    boards = np.concatenate([BOARDS, _edge_boards(well)]).astype(np.int64)
    scratch = [np.empty(n, dtype=np.int64) for n in (T.ROWS + 1, T.ROWS, T.COLS, T.COLS,
                                                     T.COLS, 8)]
    f, nr = np.empty(9, dtype=np.int64), np.empty(4, dtype=np.int64)
    counted = declined = cleared = 0
    for board in boards:
        if not K._parent(board, well, *scratch):
            assert (board == T.FULL_ROW).any()  # a full row: every child the plain way
            continue
        for piece in range(T.N_PIECES):
            for action in range(T.N_ACTIONS):
                if not K._feasible(board, piece, action):
                    continue
                lines, y, dead, want = _plain(board, piece, action, well)
                got_y, got_dead = K._child(board, piece, action, well, *scratch, f, nr)
                if got_y < 0:
                    declined += 1
                    # only a clear, or cells in the spawn rows (an overhang the piece may pass)
                    assert lines > 0 or K._top(board) < 4, (board.tolist(), piece, action)
                    cleared += lines > 0
                    continue
                assert lines == 0
                assert (got_y, got_dead) == (y, dead)
                assert f.tolist() == want, (board.tolist(), piece, action)
                counted += 1
    assert counted > 20 * declined and cleared > 50
