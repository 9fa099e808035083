"""Compiled kernels (numba) of the teacher's search: placements and board features one
board at a time, in machine code, instead of numpy's many small whole-array passes.

They are exact replacements, bit for bit, of the numpy code in ``expert`` they stand in
for (tests/game/test_kernels.py checks them against it and against tests/reference.py's
per-cell rules):

* ``expand``: every feasible placement of each plan's piece on its board (the order of
  ``np.nonzero`` on ``engine.valid_mask_rows``: plan-major, action ids ascending) with the
  drop, lock and clear of ``engine.place_rows``, the landing height and eroded cells;
* ``tetris_features`` / ``eltetris_features``: the integer board features of the
  ``tetris`` (well counted as filled) and El-Tetris evaluations;
* ``surface_features``: the optional surface terms of the ``tetris`` evaluation (pieces
  without a clean fit, bumpiness, tall-stack excess, rows with a covered hole in the well's
  run, rows short of a tetris, rows ready for one);
* ``children_best``: a plan's best continuation by one placement of a given piece under
  the ``tetris`` evaluation (the expectimax ply's inner max), with the evaluation's float
  arithmetic done in numpy's own order: the 10 low-stack products summed as numpy's
  pairwise sum sums a row of 10, El-Tetris left to right as ``expert`` writes it. Integer
  work is exact anywhere; the float operations are the same IEEE operations in the same
  order (no fast-math, no reassociation), so the values do not depend on the CPU. A
  low-stack child that clears no line is counted from its plan's figures and the piece's
  few rows (``_parent``, ``_child``) instead of placed and scanned row by row: the same
  integers, so the same values;

* ``valid_masks`` / ``place_masks``: the engine's own row-mask core (``engine.valid_mask_rows``,
  ``engine.place_rows`` and the next piece's mask of ``engine.play_step``), integer work
  only, so every caller of the engine (the planners' prefixes and plan replays, the games)
  gets the same bits for a fraction of numpy's per-call cost.

Every kernel runs on one thread; numba caches the compiled code beside this file
(``cache=True``), so a process pays the compile once per machine (a few seconds).
"""

from __future__ import annotations

import numpy as np
from numba import njit

from . import pieces as T

_ROWS = T.ROWS
_COLS = T.COLS
_FULL = T.FULL_ROW
_WALLS = 1 | (1 << (T.COLS + 1))
_INNER = T.FULL_ROW << 1
_PIECE_ROWS = T.PIECE_ROWS.astype(np.int64)  # (7, 40, 4)
_HEIGHTS = T.PIECE_HEIGHTS.astype(np.int64)  # (7, 40)
_STATIC = T.STATIC_FEASIBLE.copy()  # (7, 40)
_POINTS = T.POINTS.astype(np.int64)
_POPCOUNT = T._POPCOUNT.astype(np.int64)
ROW_TRANSITIONS = np.array(
    [bin(((r << 1) | _WALLS) ^ (((r << 1) | _WALLS) >> 1)).count("1") - 1
     for r in range(1 << T.COLS)], dtype=np.int64)
"""Filled/empty changes along a row with both walls counted as filled."""


_leaf = njit(cache=True, nogil=True, _nrt=False)
"""The decorator of the helpers that read and write arrays they are given and allocate none:
compiled without numba's reference counting (``_nrt=False``). Compiled with it, such a
helper increments and decrements the count of every array argument on each call (an
atomic operation each; the pruning pass leaves them where the helper has several returns
or loops), and in the teacher's search those calls were most of the time on a Zen 5:
``_child`` alone made 18 of them per child, 0.6 million per decision of the H = 4 search.
Integer work and control flow only change, so every result is the same bits
(docs/speed.md). Such a helper cannot allocate an array."""


@_leaf
def _feasible(board, piece, action):
    if not _STATIC[piece, action]:
        return False
    for k in range(4):
        if _PIECE_ROWS[piece, action, k] & board[k]:
            return False
    return True


@_leaf
def _place(board, piece, action, out):
    """Drop, lock and clear onto ``out`` (20,); returns (lines, landing y, eroded cells)."""
    y = _ROWS - 1
    # no collision while every piece row is above the stack's first row
    for cand in range(max(1, _top(board) - 3), _ROWS + 1):
        hit = False
        for k in range(4):
            s = _PIECE_ROWS[piece, action, k]
            if s == 0:
                continue
            r = cand + k
            row = _FULL if r >= _ROWS else board[r]
            if s & row:
                hit = True
                break
        if hit:
            y = cand - 1
            break
    cells = 0
    for r in range(_ROWS):
        out[r] = board[r]
    for k in range(4):
        s = _PIECE_ROWS[piece, action, k]
        if s != 0:
            out[y + k] |= s
            if out[y + k] == _FULL:
                cells += _POPCOUNT[s]
    lines = 0
    for r in range(_ROWS):
        if out[r] == _FULL:
            lines += 1
    if lines:
        w = _ROWS - 1
        for r in range(_ROWS - 1, -1, -1):
            if out[r] != _FULL:
                out[w] = out[r]
                w -= 1
        while w >= 0:
            out[w] = 0
            w -= 1
    return lines, y, lines * cells


@_leaf
def _landing_height(y, piece, action):
    """El-Tetris' landing height of a piece whose bounding box tops at row ``y``."""
    return (_ROWS - y) - (_HEIGHTS[piece, action] - 1) / 2.0


@njit(cache=True, nogil=True)
def _placed(n_boards, dtype):
    """The five output arrays of ``n_boards`` placements (``place`` / ``expand``)."""
    return (np.empty((n_boards, _ROWS), dtype=dtype), np.empty(n_boards, dtype=np.int64),
            np.empty(n_boards, dtype=np.bool_), np.empty(n_boards, dtype=np.float64),
            np.empty(n_boards, dtype=np.int64))


@_leaf
def _store(k, board, piece, action, after, lines, dead, landing, eroded, out):
    """Place ``piece`` by ``action`` on ``board`` into ``out`` and write the result as
    entry ``k`` of the output arrays."""
    cl, y, er = _place(board, piece, action, out)
    for r in range(_ROWS):
        after[k, r] = out[r]
    lines[k] = cl
    dead[k] = out[0] != 0
    landing[k] = _landing_height(y, piece, action)
    eroded[k] = er


@_leaf
def _top(board):
    """The first non-empty row (20 for an empty board)."""
    for r in range(_ROWS):
        if board[r] != 0:
            return r
    return _ROWS


@_leaf
def _well_bits(row):
    """Well cells of one row mask: empty with both neighbours filled (walls count), shifted
    up by one (bits 1..10)."""
    walled = (row << 1) | _WALLS
    return ~walled & (walled << 1) & (walled >> 1) & _INNER


@_leaf
def _wells(board, mask, start, levels):
    """El-Tetris' cumulative wells of ``board | mask`` from row ``start`` down (the rows above
    must hold no well cell): a run of L well cells costs 1 + 2 + ... + L.

    ``levels[k]`` holds the columns whose run reaches k + 1 cells at the current row (the
    levels nest), so each well cell is counted once per cell of its run above and at it."""
    total = 0
    n_levels = 0
    for r in range(start, _ROWS):
        cells, n_levels = _wells_row(_well_bits(board[r] | mask), levels, n_levels)
        total += cells
    return total


@njit(cache=True, nogil=True, inline="always")
def _wells_row(well, levels, n_levels):
    """One row of ``_wells``: the row's well cells ``well`` deepen the runs in ``levels``
    (``n_levels`` deep so far); returns (the cost they add, the new depth)."""
    total = 0
    carry = well
    k = 0
    while carry:
        old = levels[k] if k < n_levels else 0
        levels[k] = carry
        total += _POPCOUNT[carry >> 1]
        carry = old & well
        k += 1
    return total, k


@_leaf
def _tetris_features(board, well_column, out, levels):
    """``expert.tetris_board_features``' six integers of one board into ``out``."""
    bit = 1 << well_column
    # the empty rows above the stack: row transitions of the bare well, nothing else
    start = max(_top(board) - 1, 0)
    row_t = start * ROW_TRANSITIONS[bit]
    col_t = 0
    covered_cells = 0
    filled = 0
    well_cells = 0
    max_h = 0
    cov = 0
    # the cumulative wells in the same pass (``_wells`` from ``start``), unless a bare well
    # column next to a wall (columns 1 and 8) makes wells in the empty rows above it too
    fused = _well_bits(bit) == 0
    wells = 0
    n_levels = 0
    for r in range(start, _ROWS):
        m = board[r] | bit
        row_t += ROW_TRANSITIONS[m]
        below = (board[r + 1] | bit) if r + 1 < _ROWS else _FULL
        col_t += _POPCOUNT[m ^ below]
        cov |= board[r]
        covered_cells += _POPCOUNT[cov & ~bit]
        filled += _POPCOUNT[board[r] & ~bit]
        well_cells += (board[r] >> well_column) & 1
        if cov & ~bit:
            max_h += 1
        if fused:
            cells, n_levels = _wells_row(_well_bits(m), levels, n_levels)
            wells += cells
    out[0] = row_t
    out[1] = col_t
    out[2] = covered_cells - filled
    out[3] = wells if fused else _wells(board, bit, 0, levels)
    out[4] = well_cells
    out[5] = max_h


@_leaf
def _eltetris_features(board, out, levels):
    """Row transitions, column transitions, holes and cumulative wells of one board."""
    start = max(_top(board) - 1, 0)
    row_t = start * ROW_TRANSITIONS[0]
    col_t = 0
    covered_cells = 0
    filled = 0
    cov = 0
    for r in range(start, _ROWS):
        row_t += ROW_TRANSITIONS[board[r]]
        below = board[r + 1] if r + 1 < _ROWS else _FULL
        col_t += _POPCOUNT[board[r] ^ below]
        cov |= board[r]
        covered_cells += _POPCOUNT[cov]
        filled += _POPCOUNT[board[r]]
    out[0] = row_t
    out[1] = col_t
    out[2] = covered_cells - filled
    out[3] = _wells(board, 0, start, levels)


def _piece_columns():
    """Per (piece, action): the columns the piece covers (``(7, 40, 4)``, the first
    ``_N_PIECE_COLS[p, a]`` of them used) and, per column, the row offset in the bounding box
    of the piece's lowest cell there (``(7, 40, 10)``, -1: no cell)."""
    cols = np.zeros((T.N_PIECES, T.N_ACTIONS, 4), dtype=np.int64)
    n = np.zeros((T.N_PIECES, T.N_ACTIONS), dtype=np.int64)
    lowest = np.full((T.N_PIECES, T.N_ACTIONS, _COLS), -1, dtype=np.int64)
    for p in range(T.N_PIECES):
        for a in range(T.N_ACTIONS):
            if not _STATIC[p, a]:
                continue
            for c in range(_COLS):
                ks = [k for k in range(4) if (_PIECE_ROWS[p, a, k] >> c) & 1]
                if ks:
                    lowest[p, a, c] = max(ks)
                    cols[p, a, n[p, a]] = c
                    n[p, a] += 1
    return cols, n, lowest


_PIECE_COLS, _N_PIECE_COLS, _LOWEST = _piece_columns()
_GAPS = np.where(_LOWEST >= 0, _HEIGHTS[:, :, None] - 1 - _LOWEST, -1)
"""Per (piece, action, column): how far above the bounding box's bottom the piece's lowest
cell in that column is (-1: the piece has no cell there)."""
N_SURFACE = 6
_LOWBIT = np.array([(x & -x).bit_length() - 1 for x in range(1 << T.COLS)], dtype=np.int64)
"""The index of the lowest set bit of a row mask (-1 for 0)."""


@_leaf
def _surface(board, well_column, h, out):
    """The six surface terms of one board into ``out`` (``expert.SURFACE_TERMS``):

    0. the pieces J, L, O, S, Z, T without a clean fit: no placement outside the well column
       whose every column's lowest cell lands on that column's top (no hole made);
    1. bumpiness outside the well: the sum of |h_c - h_c'| over neighbouring columns, the
       well column skipped;
    2. the squared excess of the tallest column outside the well over 8 rows;
    3. the rows of the well's open run (the well column empty from the top down) that hold
       a covered hole outside the well: each takes a vertical I's cell without clearing;
    4. the rows a vertical I in the well would leave uncleared: 4 minus the rows ready;
    5. the rows ready for a tetris: full outside the well, consecutive upwards from the
       bottom of the well's run.
    """
    _surface_terms(board, well_column, h, out, True, True)


@njit(cache=True, nogil=True, inline="always")
def _surface_terms(board, well_column, h, out, columns, misfit):
    """``_surface``, where ``columns`` (terms 1 and 2, and 0) and ``misfit`` (term 0, the
    costly one) say which terms need computing; a term not computed is left 0."""
    out[0] = 0
    out[1] = 0
    out[2] = 0
    if columns:
        _column_terms(board, well_column, h, out, misfit)
    _well_terms(board, well_column, out)


@njit(cache=True, nogil=True, inline="always")
def _column_terms(board, well_column, h, out, misfit):
    """Terms 0 (where ``misfit``), 1 and 2 of ``_surface``: the ones of column heights."""
    for c in range(_COLS):
        h[c] = 0
    for r in range(_ROWS - 1, -1, -1):
        row = board[r]
        for c in range(_COLS):
            if (row >> c) & 1:
                h[c] = _ROWS - r
    misfits = 0
    for p in range(1, T.N_PIECES if misfit else 1):
        fit = False
        for a in range(T.N_ACTIONS):
            if not _STATIC[p, a]:
                continue
            ok = True
            level = -1
            first = True
            for c in range(_COLS):
                g = _GAPS[p, a, c]
                if g < 0:
                    continue
                if c == well_column:
                    ok = False
                    break
                v = h[c] - g
                if first:
                    level = v
                    first = False
                elif v != level:
                    ok = False
                    break
            if ok and level >= 0:
                fit = True
                break
        if not fit:
            misfits += 1
    bump = 0
    tallest = 0
    prev = -1
    for c in range(_COLS):
        if c == well_column:
            continue
        if prev >= 0:
            bump += abs(h[c] - h[prev])
        prev = c
        if h[c] > tallest:
            tallest = h[c]
    excess = tallest - 8
    out[0] = misfits
    out[1] = bump
    out[2] = excess * excess if excess > 0 else 0


@njit(cache=True, nogil=True, inline="always")
def _well_terms(board, well_column, out):
    """Terms 3, 4 and 5 of ``_surface``: the ones of the well's open run."""
    bit = 1 << well_column
    outside = _FULL & ~bit
    covered = 0
    garbage = 0
    top = _top(board)  # the empty rows above the stack change nothing but the run's bottom
    bottom = top - 1
    for r in range(top, _ROWS):
        row = board[r]
        if row & bit:
            break
        if covered & ~row & outside:
            garbage += 1
        covered |= row & outside
        bottom = r
    ready = 0
    r = bottom
    while r >= 0 and board[r] == outside:
        ready += 1
        r -= 1
    out[3] = garbage
    out[4] = 4 - ready if ready < 4 else 0
    out[5] = ready


@_leaf
def _surface_value(board, well_column, w, h, f):
    """The surface terms weighted by ``w`` (6,), summed left to right.

    A term whose weight is zero is not computed: its product would be that zero itself
    (every term is a finite count >= 0, and ``f * +-0.0`` is ``+-0.0``), so the sum is the
    same bit for bit."""
    misfit = w[0] != 0.0
    _surface_terms(board, well_column, h, f, misfit or w[1] != 0.0 or w[2] != 0.0, misfit)
    return _surface_sum(f, w)


@njit(cache=True, nogil=True, inline="always")
def _surface_sum(f, w):
    """The terms ``f`` weighted by ``w``, summed left to right, a zero weight standing for
    its product (``_surface_value``)."""
    v = np.float64(f[0]) * w[0] if w[0] != 0.0 else w[0]
    for k in range(1, N_SURFACE):
        v = v + (np.float64(f[k]) * w[k] if w[k] != 0.0 else w[k])
    return v


@njit(cache=True, nogil=True)
def surface_features(rows, well_column):
    """``(B, 20)`` row masks -> ``(B, 6)`` int64: ``_surface``'s terms of each board."""
    out = np.empty((rows.shape[0], N_SURFACE), dtype=np.int64)
    board = np.empty(_ROWS, dtype=np.int64)
    h = np.empty(_COLS, dtype=np.int64)
    for b in range(rows.shape[0]):
        for r in range(_ROWS):
            board[r] = rows[b, r]
        _surface(board, well_column, h, out[b])
    return out


@njit(cache=True, nogil=True)
def surface_weighted(rows, well_column, surface):
    """``(B, 20)`` row masks and ``surface (B, 6)`` weights -> ``(B,)`` float64: each
    board's ``_surface_value`` (the terms of zero weight not computed)."""
    out = np.empty(rows.shape[0], dtype=np.float64)
    board = np.empty(_ROWS, dtype=np.int64)
    h = np.empty(_COLS, dtype=np.int64)
    f = np.empty(N_SURFACE, dtype=np.int64)
    for b in range(rows.shape[0]):
        for r in range(_ROWS):
            board[r] = rows[b, r]
        out[b] = _surface_value(board, well_column, surface[b], h, f)
    return out


@njit(cache=True, nogil=True)
def tetris_features(rows, well_column):
    """``(B, 20)`` row masks -> ``(B, 6)`` int64: ``expert.tetris_board_features``."""
    out = np.empty((rows.shape[0], 6), dtype=np.int64)
    board = np.empty(_ROWS, dtype=np.int64)
    levels = np.empty(_ROWS, dtype=np.int64)
    for b in range(rows.shape[0]):
        for r in range(_ROWS):
            board[r] = rows[b, r]
        _tetris_features(board, well_column, out[b], levels)
    return out


@njit(cache=True, nogil=True)
def eltetris_features(rows):
    """``(B, 20)`` row masks -> ``(B, 4)`` int64: row and column transitions, holes, wells."""
    out = np.empty((rows.shape[0], 4), dtype=np.int64)
    board = np.empty(_ROWS, dtype=np.int64)
    levels = np.empty(_ROWS, dtype=np.int64)
    for b in range(rows.shape[0]):
        for r in range(_ROWS):
            board[r] = rows[b, r]
        _eltetris_features(board, out[b], levels)
    return out


@njit(cache=True, nogil=True)
def expand(rows, pieces, over):
    """Every feasible placement of ``pieces[i]`` on ``rows[i]`` (none where ``over[i]``).

    Returns ``(parent, action, after (n, 20) int32, lines, game_over, landing_height,
    eroded_cells)`` in ``np.nonzero`` order of the feasibility masks."""
    b_n = rows.shape[0]
    cap = 0
    for i in range(b_n):
        if not over[i]:
            cap += T.N_ACTIONS
    parent = np.empty(cap, dtype=np.int64)
    action = np.empty(cap, dtype=np.int64)
    after, lines, dead, landing, eroded = _placed(cap, np.int32)
    board = np.empty(_ROWS, dtype=np.int64)
    out = np.empty(_ROWS, dtype=np.int64)
    n = 0
    for i in range(b_n):
        if over[i]:
            continue
        for r in range(_ROWS):
            board[r] = rows[i, r]
        p = pieces[i]
        for a in range(T.N_ACTIONS):
            if not _feasible(board, p, a):
                continue
            _store(n, board, p, a, after, lines, dead, landing, eroded, out)
            parent[n] = i
            action[n] = a
            n += 1
    return (parent[:n], action[:n], after[:n], lines[:n], dead[:n], landing[:n],
            eroded[:n])


@njit(cache=True, nogil=True, inline="always")
def _popcount20(x):
    return _POPCOUNT[x & _FULL] + _POPCOUNT[x >> _COLS]


@njit(cache=True, nogil=True, inline="always")
def _run_cost(mask):
    """El-Tetris' cumulative wells of one column whose well cells are the bits of ``mask``
    (bit r: row r): a run of L cells costs 1 + 2 + ... + L, the sum over j of the cells
    with j more well cells below them in their run."""
    total = 0
    while mask:
        total += _popcount20(mask)
        mask &= mask >> 1
    return total


@_leaf
def _parent(board, well_column, m, wb, coltop, colwell, fcol, st):
    """What ``_child`` needs of a plan's board, once for all its children:

    ``m (21,)`` the rows with the well column filled (``m[20]``: the floor), ``wb (20,)`` their
    well cells (``_well_bits``), ``coltop (10,)`` each column's first filled row (20: none),
    ``colwell (10,)`` each column's well cells as a mask of rows, ``fcol (10,)`` their
    cumulative wells; ``st``: the board's row transitions, column transitions, holes
    (outside the well), cumulative wells and cells in the well column (the integers of
    ``_tetris_features``), the first row with a cell outside the well, the first row with
    the well cell filled (20: none of either) and the rows holding a hole outside the well,
    as a mask. Returns False where a row of ``board`` is full (``_place`` would clear it
    whatever the piece does): its children are then placed and counted the plain way."""
    bit = 1 << well_column
    outside = _FULL & ~bit
    full = False
    row_t = 0
    holes = 0
    holerows = 0
    well_cells = 0
    first_out = _ROWS
    first_well = _ROWS
    cov = 0
    seen = 0
    for c in range(_COLS):
        coltop[c] = _ROWS
        colwell[c] = 0
    for r in range(_ROWS):
        row = board[r]
        full |= row == _FULL
        mr = row | bit
        m[r] = mr
        row_t += ROW_TRANSITIONS[mr]
        hole = cov & ~row & outside
        if hole:
            holerows |= 1 << r
            holes += _POPCOUNT[hole]
        cov |= row
        if row & bit:
            well_cells += 1
            if first_well == _ROWS:
                first_well = r
        if first_out == _ROWS and row & outside:
            first_out = r
        new = row & ~seen
        while new:
            coltop[_LOWBIT[new]] = r
            new &= new - 1
        seen |= row
        w = _well_bits(mr)
        wb[r] = w
        x = w >> 1
        while x:
            colwell[_LOWBIT[x]] |= 1 << r
            x &= x - 1
    m[_ROWS] = _FULL
    col_t = 0
    for r in range(_ROWS):
        col_t += _POPCOUNT[m[r] ^ m[r + 1]]
    wells = 0
    for c in range(_COLS):
        fcol[c] = _run_cost(colwell[c])
        wells += fcol[c]
    st[0] = row_t
    st[1] = col_t
    st[2] = holes
    st[3] = wells
    st[4] = well_cells
    st[5] = first_out
    st[6] = first_well
    st[7] = holerows
    return not full


@_leaf
def _child(board, piece, action, well_column, m, wb, coltop, colwell, fcol, st, f, nr):
    """``_place`` and then ``_tetris_features`` and ``_well_terms`` of the board it makes,
    from ``_parent``'s figures of ``board`` and the piece's few rows, where the placement
    clears no line and the piece lands on its columns' first filled cells (then the drop's
    landing row is the least over the piece's columns of the row above that cell less the
    piece's lowest cell there, and every cell of the piece lies above every filled cell of
    its columns). The same integers, by other arithmetic.

    Writes ``f[0:6]`` (``_tetris_features``) and ``f[6:9]`` (well garbage, ready deficit,
    ready rows) and returns the landing row and whether row 0 is filled after it, or
    ``(-1, False)`` where it does not apply (a line cleared, or no landing row from the
    column tops: a piece under an overhang of the spawn rows), for the caller to place and
    count the plain way. ``nr (4,)``: scratch, the piece's rows with it placed."""
    y = _ROWS
    for j in range(_N_PIECE_COLS[piece, action]):
        c = _PIECE_COLS[piece, action, j]
        t = coltop[c] - 1 - _LOWEST[piece, action, c]
        if t < y:
            y = t
    if y < 0:
        return -1, False
    h = _HEIGHTS[piece, action]
    bit = 1 << well_column
    outside = _FULL & ~bit
    row_t = st[0]
    col_t = st[1]
    well_cells = st[4]
    first_out = st[5]
    first_well = st[6]
    changed = 0
    above = m[y - 1] if y > 0 else m[0]  # row 0 has no pair above it
    if y > 0:
        col_t -= _POPCOUNT[above ^ m[y]]
    for k in range(h):
        s = _PIECE_ROWS[piece, action, k]
        r = y + k
        if (board[r] | s) == _FULL:
            return -1, False
        new = m[r] | s
        nr[k] = new
        row_t += ROW_TRANSITIONS[new] - ROW_TRANSITIONS[m[r]]
        col_t -= _POPCOUNT[m[r] ^ m[r + 1]]
        if k > 0 or y > 0:
            col_t += _POPCOUNT[above ^ new]
        above = new
        if s & bit:
            well_cells += 1
            if r < first_well:
                first_well = r
        if s & outside and r < first_out:
            first_out = r
        changed |= _well_bits(new) ^ wb[r]
    col_t += _POPCOUNT[above ^ m[y + h]]
    holes = st[2]
    holerows = st[7]
    for j in range(_N_PIECE_COLS[piece, action]):
        c = _PIECE_COLS[piece, action, j]
        if c == well_column:
            continue
        below = y + _LOWEST[piece, action, c] + 1  # the first row under the piece
        gap = coltop[c] - below
        if gap > 0:
            holes += gap
            holerows |= ((1 << coltop[c]) - 1) & ~((1 << below) - 1)
    wells = st[3]
    x = changed >> 1
    while x:
        c = _LOWBIT[x]
        x &= x - 1
        mask = colwell[c]
        for k in range(h):
            w = (_well_bits(nr[k]) >> (c + 1)) & 1
            mask = (mask & ~(1 << (y + k))) | (w << (y + k))
        wells += _run_cost(mask) - fcol[c]
    f[0] = row_t
    f[1] = col_t
    f[2] = holes
    f[3] = wells
    f[4] = well_cells
    f[5] = _ROWS - first_out
    # the well's open run ends above its first filled cell
    bottom = first_well - 1
    f[6] = _popcount20(holerows & ((1 << (bottom + 1)) - 1))
    ready = 0
    r = bottom
    while r >= 0 and ((nr[r - y] if r >= y and r < y + h else m[r]) & ~bit) == outside:
        ready += 1
        r -= 1
    f[7] = 4 - ready if ready < 4 else 0
    f[8] = ready
    return y, (board[0] != 0) or y == 0


@njit(cache=True, nogil=True)
def _scan(rows, pieces, over, landing, eroded, points, small, root, weights, low, death,
          well_column, elt, surface, has_surface, width, store):
    """The children's values of ``children_best`` and ``children_top`` in one loop: per plan
    its best value (``best``), and with ``store`` its ``width`` best children's records.

    A low-stack child that clears no line is counted from the plan's figures (``_parent``,
    ``_child``: the same integers) unless its root weights a surface term of the column
    heights; every other child is placed (``_place``) and its board scanned. The float
    arithmetic after the integers is the same either way."""
    n_plans = rows.shape[0]
    best = np.full(n_plans, -np.inf)
    cap = n_plans * width if store else 0
    parent = np.empty(cap, dtype=np.int64)
    action = np.empty(cap, dtype=np.int64)
    after = np.empty((cap, _ROWS), dtype=np.int32)
    c_land = np.empty(cap, dtype=np.float64)
    c_ero = np.empty(cap, dtype=np.float64)
    c_pts = np.empty(cap, dtype=np.float64)
    c_small = np.empty(cap, dtype=np.bool_)
    c_over = np.empty(cap, dtype=np.bool_)
    value = np.empty(cap, dtype=np.float64)
    board = np.empty(_ROWS, dtype=np.int64)
    out = np.empty(_ROWS, dtype=np.int64)
    f = np.empty(9, dtype=np.int64)
    levels = np.empty(_ROWS, dtype=np.int64)
    p_ = np.empty(10, dtype=np.float64)
    h = np.empty(_COLS, dtype=np.int64)
    sf = np.empty(N_SURFACE, dtype=np.int64)
    rm = np.empty(_ROWS + 1, dtype=np.int64)  # ``_parent``'s figures of the plan's board
    wb = np.empty(_ROWS, dtype=np.int64)
    coltop = np.empty(_COLS, dtype=np.int64)
    colwell = np.empty(_COLS, dtype=np.int64)
    fcol = np.empty(_COLS, dtype=np.int64)
    st = np.empty(8, dtype=np.int64)
    nr = np.empty(4, dtype=np.int64)
    m = 0
    last = -1  # the plan whose board and root ``board``, ``quick`` and the figures are of
    quick = False
    for i in range(n_plans):
        if over[i]:
            continue
        g = root[i]
        piece = pieces[i]
        same = last >= 0 and root[last] == g
        if same:
            for r in range(_ROWS):
                if rows[i, r] != board[r]:
                    same = False
                    break
        last = i
        if not same:  # a plan's children of each piece share its board's figures
            for r in range(_ROWS):
                board[r] = rows[i, r]
            # the low-stack children from the plan's figures, unless a surface term of the
            # column heights is weighted
            quick = low[g] and not (has_surface[g] and (surface[g, 0] != 0.0
                                                        or surface[g, 1] != 0.0
                                                        or surface[g, 2] != 0.0))
            if quick:
                quick = _parent(board, well_column, rm, wb, coltop, colwell, fcol, st)
        k = 0  # children kept so far (``store``), in slots m .. m + k - 1, best first
        for a in range(T.N_ACTIONS):
            if not _feasible(board, piece, a):
                continue
            y = -1
            if quick:
                y, dead = _child(board, piece, a, well_column, rm, wb, coltop, colwell, fcol,
                                 st, f, nr)
            counted = y >= 0
            if counted:
                cl, er = 0, 0
                if store:  # the child's rows, for the kept
                    for r in range(_ROWS):
                        out[r] = board[r]
                    for t in range(_HEIGHTS[piece, a]):
                        out[y + t] |= _PIECE_ROWS[piece, a, t]
            else:
                cl, y, er = _place(board, piece, a, out)
                dead = out[0] != 0
            lh = landing[i] + _landing_height(y, piece, a)
            ero = eroded[i] + er
            sm = small[i] or (cl > 0 and cl < 4)
            if low[g]:
                if not counted:
                    _tetris_features(out, well_column, f, levels)
                p_[0] = lh * weights[g, 0]
                p_[1] = ero * weights[g, 1]
                p_[2] = np.float64(f[0]) * weights[g, 2]
                p_[3] = np.float64(f[1]) * weights[g, 3]
                p_[4] = np.float64(f[2]) * weights[g, 4]
                p_[5] = np.float64(f[3]) * weights[g, 5]
                p_[6] = (points[i] + _POINTS[cl]) * weights[g, 6]
                p_[7] = np.float64(f[4]) * weights[g, 7]
                p_[8] = (1.0 if sm else 0.0) * weights[g, 8]
                p_[9] = np.float64(f[5]) * weights[g, 9]
                # numpy's pairwise sum of a row of 10
                v = (((p_[0] + p_[1]) + (p_[2] + p_[3])) + ((p_[4] + p_[5]) + (p_[6] + p_[7])))
                v = (v + p_[8]) + p_[9]
                if has_surface[g]:
                    if counted:
                        sf[0], sf[1], sf[2] = 0, 0, 0
                        sf[3], sf[4], sf[5] = f[6], f[7], f[8]
                        v = v + _surface_sum(sf, surface[g])
                    else:
                        v = v + _surface_value(out, well_column, surface[g], h, sf)
            else:
                _eltetris_features(out, f, levels)
                board_terms = (((elt[2] * np.float64(f[0]) + elt[3] * np.float64(f[1]))
                                + elt[4] * np.float64(f[2])) + elt[5] * np.float64(f[3]))
                v = (elt[0] * lh + elt[1] * ero) + board_terms
            v = v - death[g] * (1.0 if dead else 0.0)
            if v > best[i]:
                best[i] = v
            if not store:
                continue
            # its place among the kept: after every kept value >= v (earlier actions win ties)
            j = k
            while j > 0 and value[m + j - 1] < v:
                j -= 1
            if j >= width:
                continue
            for t in range(k if k < width else width - 1, j, -1):  # shift the worse down
                s_, d_ = m + t - 1, m + t
                action[d_] = action[s_]
                for r in range(_ROWS):
                    after[d_, r] = after[s_, r]
                c_land[d_], c_ero[d_], c_pts[d_] = c_land[s_], c_ero[s_], c_pts[s_]
                c_small[d_], c_over[d_], value[d_] = c_small[s_], c_over[s_], value[s_]
            d_ = m + j
            action[d_] = a
            for r in range(_ROWS):
                after[d_, r] = out[r]
            c_land[d_], c_ero[d_], c_pts[d_] = lh, ero, points[i] + _POINTS[cl]
            c_small[d_], c_over[d_], value[d_] = sm, dead, v
            if k < width:
                k += 1
        for t in range(k):
            parent[m + t] = i
        m += k
    return best, (parent[:m], action[:m], after[:m], c_land[:m], c_ero[:m], c_pts[:m],
                  c_small[:m], c_over[:m], value[:m])


@njit(cache=True, nogil=True)
def children_best(rows, pieces, over, landing, eroded, points, small, root, weights, low,
                  death, well_column, elt, surface, has_surface):
    """Per plan i, the best ``tetris`` value over every feasible placement of
    ``pieces[i]`` after it, ``(n,)`` float64 (-inf: none, or the plan's game is over).

    A child's value is ``expert._Plans.values``' of the plan extended by that placement,
    with its root's ``weights[root[i]]`` (10, TETRIS_TERMS order), ``low[root[i]]`` and
    ``death[root[i]]``; ``elt``: El-Tetris' six weights (landing height, eroded cells,
    row transitions, column transitions, holes, wells); ``surface[root[i]]`` (6,): the
    surface terms' weights, added after the low-stack sum where ``has_surface[root[i]]``."""
    return _scan(rows, pieces, over, landing, eroded, points, small, root, weights, low,
                 death, well_column, elt, surface, has_surface, 1, False)[0]


@njit(cache=True, nogil=True)
def children_top(rows, pieces, over, landing, eroded, points, small, root, weights, low,
                 death, well_column, elt, surface, has_surface, width):
    """Per plan i, its ``width`` best children by ``children_best``'s values, best first,
    ties to the lower action: the children ``expert._Plans.children`` builds, valued by
    ``values``, then picked (tests/game/test_search_ply.py's numpy reference), without
    building the others.

    Returns ``(parent, action, after (m, 20) int32, landing, eroded, points, small, over,
    value)`` of the m selected children, grouped by plan in increasing order."""
    return _scan(rows, pieces, over, landing, eroded, points, small, root, weights, low,
                 death, well_column, elt, surface, has_surface, width, True)[1]


@njit(cache=True, nogil=True)
def place(rows, pieces, actions):
    """``expert.placement_parts``: one given (feasible) placement on each board; returns
    ``(after (B, 20), lines, game_over, landing_height, eroded_cells)``."""
    b_n = rows.shape[0]
    after, lines, dead, landing, eroded = _placed(b_n, rows.dtype)
    board = np.empty(_ROWS, dtype=np.int64)
    out = np.empty(_ROWS, dtype=np.int64)
    for i in range(b_n):
        for r in range(_ROWS):
            board[r] = rows[i, r]
        _store(i, board, pieces[i], actions[i], after, lines, dead, landing, eroded, out)
    return after, lines, dead, landing, eroded


@njit(cache=True, nogil=True)
def replay(root, actions, pieces):
    """``score._replayed``'s plan records of N plans played from the one board ``root``
    (20,): step h places ``pieces[i, h]`` by ``actions[i, h]`` on every plan whose action
    there is not -1, until a step where no plan has one (``expert._Plans.extend``'s sums,
    in its order). Returns ``(rows (N, 20) root.dtype, landing, eroded, points, small,
    over)``."""
    n, length = actions.shape
    rows = np.empty((n, _ROWS), dtype=root.dtype)
    landing = np.zeros(n)
    eroded = np.zeros(n)
    points = np.zeros(n)
    small = np.zeros(n, dtype=np.bool_)
    over = np.zeros(n, dtype=np.bool_)
    steps = length
    for h in range(length):
        if not (actions[:, h] >= 0).any():
            steps = h
            break
    board = np.empty(_ROWS, dtype=np.int64)
    out = np.empty(_ROWS, dtype=np.int64)
    for i in range(n):
        for r in range(_ROWS):
            board[r] = root[r]
        for h in range(steps):
            a = actions[i, h]
            if a < 0:
                continue
            cl, y, er = _place(board, pieces[i, h], a, out)
            landing[i] = landing[i] + _landing_height(y, pieces[i, h], a)
            eroded[i] = eroded[i] + er
            points[i] = points[i] + _POINTS[cl]
            small[i] = small[i] | ((cl > 0) & (cl < 4))
            over[i] = over[i] | (out[0] != 0)
            for r in range(_ROWS):
                board[r] = out[r]
        for r in range(_ROWS):
            rows[i, r] = board[r]
    return rows, landing, eroded, points, small, over


# ---------------------------------------------------------------------------- the engine's core
@_leaf
def _mask_into(board, piece, out):
    """Write the feasible actions of ``piece`` on ``board`` into ``out (40,)``; returns
    whether any is."""
    found = False
    for a in range(T.N_ACTIONS):
        f = _feasible(board, piece, a)
        out[a] = f
        found |= f
    return found


@njit(cache=True, nogil=True)
def valid_masks(rows, pieces):
    """``engine.valid_mask_rows``: ``(B, 20)`` row masks, ``(B,)`` pieces -> ``(B, 40)``
    bool feasibility."""
    out = np.empty((rows.shape[0], T.N_ACTIONS), dtype=np.bool_)
    for i in range(rows.shape[0]):
        _mask_into(rows[i], pieces[i], out[i])
    return out


@njit(cache=True, nogil=True)
def place_masks(rows, pieces, actions, next_pieces, with_next):
    """``engine.place_rows`` (drop, lock, clear; the actions must be feasible) on each
    board, and with ``with_next`` the feasible actions of ``next_pieces[i]`` on the board
    after it, a board where there is none being game over (``engine.play_step``).

    Returns ``(after (B, 20) rows.dtype, lines int64, game_over, next_mask (B, 40) bool)``;
    without ``with_next`` the mask is ``(0, 40)`` and only the row-0 rule ends a game."""
    b_n = rows.shape[0]
    after = np.empty((b_n, _ROWS), dtype=rows.dtype)
    lines = np.empty(b_n, dtype=np.int64)
    over = np.empty(b_n, dtype=np.bool_)
    masks = np.empty((b_n if with_next else 0, T.N_ACTIONS), dtype=np.bool_)
    for i in range(b_n):
        cl, _, _ = _place(rows[i], pieces[i], actions[i], after[i])
        lines[i] = cl
        dead = after[i, 0] != 0
        if with_next:
            dead |= not _mask_into(after[i], next_pieces[i], masks[i])
        over[i] = dead
    return after, lines, over, masks
