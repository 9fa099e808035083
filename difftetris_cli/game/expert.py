"""The heuristic expert of DESIGN.md §3: a batched two-piece search.

For the current piece c and the next piece n it places every feasible a_c, then
every feasible a_n on each result (at most 40 x 40 boards in one batched call),
evaluates the final boards, and scores each a_c by its best continuation.

Two board evaluations are available:

* ``heuristic``: the section-2 rollout score (lines over both placements).
* ``eltetris`` (the default for data generation): El-Tetris' six features
  (landing height, eroded piece cells, row and column transitions, holes,
  cumulative wells) with its published weights, summed over the two placements
  for the per-placement terms. It is far stronger than the section-2 score
  (see docs/reproduction.md), so the dataset it produces is cleaner.
* ``tetris``: plays for points (a well kept open for tetrises while the stack is low,
  El-Tetris when it is high), with tuned weights and an optional expectimax ply over the
  unknown third piece; see the section at the end of this module and docs/teacher.md.

A placement that ends the game (row 0 filled, or no feasible move for the next
piece) costs ``death_penalty``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from . import engine as T

ELTETRIS_WEIGHTS = {
    "landing_height": -4.500158825082766,
    "eroded_cells": 3.4181268101392694,
    "row_transitions": -3.2178882868487753,
    "col_transitions": -9.348695305445199,
    "holes": -7.899265427351652,
    "wells": -3.3855972247263626,
}
EXPERT_EVALS = ("eltetris", "heuristic", "tetris")
DEFAULT_EXPERT_EVAL = "eltetris"
"""El-Tetris reaches the 2000 cap in 20/20 episodes, the section-2 score in 15/20 (docs)."""
EXPERT_DEATH_PENALTY = 1.0e4

_WALLED = np.arange(1 << T.COLS)
_ROW_TRANSITIONS = np.array(
    [bin(((r << 1) | 1 | (1 << (T.COLS + 1))) ^ (((r << 1) | 1 | (1 << (T.COLS + 1))) >> 1))
     .count("1") - 1 for r in _WALLED],
    dtype=np.int64,
)
"""Filled/empty changes along a row with both walls counted as filled."""


_PACKED_SHAPES = np.bitwise_or.reduce(
    T.PIECE_ROWS.astype(np.int64) << (10 * np.arange(4, dtype=np.int64)), axis=-1)
"""``(7, 40)`` int64: the piece's four row masks side by side, 10 bits each."""
_FLOOR4 = np.full((1, 4), T.FULL_ROW, dtype=np.int64)


def _landing(rows: np.ndarray, packed: np.ndarray) -> np.ndarray:
    """``engine.landing_rows`` for pieces given as packed row masks ``(B,)``: every
    4-row window of the board (padded with a full floor) packed the same way, so one
    AND per offset finds the collisions (the same first collision, the same row)."""
    b = rows.shape[0]
    padded = np.concatenate([rows.astype(np.int64), np.broadcast_to(_FLOOR4, (b, 4))], axis=1)
    windows = (padded[:, 0:T.ROWS + 1] | (padded[:, 1:T.ROWS + 2] << 10)
               | (padded[:, 2:T.ROWS + 3] << 20) | (padded[:, 3:T.ROWS + 4] << 30))
    collide = (windows & packed[:, None]) != 0  # (B, 21)
    collide[:, T.ROWS] = True  # the floor always stops the piece
    return np.argmax(collide[:, 1:], axis=1)


def placement_parts(
    rows: np.ndarray, pieces: np.ndarray, actions: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Place and return ``(rows_after, lines, game_over, landing_height, eroded_cells)``.

    The drop, lock and clear of ``engine.place_rows`` (the same boards, lines and game
    overs), with the landing row found once for the placement and the eroded cells."""
    pieces = np.asarray(pieces, dtype=np.int64)
    actions = np.asarray(actions, dtype=np.int64)
    b = rows.shape[0]
    y = _landing(rows, _PACKED_SHAPES[pieces, actions])
    shapes = T.PIECE_ROWS[pieces, actions]
    h = T.PIECE_HEIGHTS[pieces, actions]
    padded = np.concatenate([rows, np.full((b, 4), T.FULL_ROW, dtype=rows.dtype)], axis=1)
    ar = np.arange(b)
    # eroded cells: (lines cleared) x (piece cells in the cleared rows)
    piece_cells_in_full = np.zeros(b, dtype=np.int64)
    for i in range(4):
        r = np.minimum(y + i, T.ROWS - 1)
        valid = shapes[:, i] != 0
        merged = rows[ar, r] | shapes[:, i]
        piece_cells_in_full += np.where(valid & (merged == T.FULL_ROW),
                                        T._POPCOUNT[shapes[:, i]], 0)
        padded[ar, y + i] |= shapes[:, i]
    after = padded[:, :T.ROWS]
    full = after == T.FULL_ROW
    lines = full.sum(axis=1)
    if lines.any():
        order = np.argsort(~full, axis=1, kind="stable")  # full rows first, order kept
        after = np.take_along_axis(after, order, axis=1)
        after[np.arange(T.ROWS)[None, :] < lines[:, None]] = 0
    lines = lines.astype(np.int64)
    landing_height = T.ROWS - y - (h - 1) / 2.0
    return after, lines, after[:, 0] != 0, landing_height, lines * piece_cells_in_full


def placement_terms(
    rows: np.ndarray, pieces: np.ndarray, actions: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Place and return ``(rows_after, lines, game_over, landing_height + eroded term)``."""
    after, lines, over, landing_height, eroded = placement_parts(rows, pieces, actions)
    w = ELTETRIS_WEIGHTS
    term = w["landing_height"] * landing_height + w["eroded_cells"] * eroded
    return after, lines, over, term


def eltetris_board_terms(rows: np.ndarray) -> np.ndarray:
    """Board part of the El-Tetris evaluation, ``(B,)``."""
    w = ELTETRIS_WEIGHTS
    row_t = _ROW_TRANSITIONS[rows].sum(axis=1)
    below = np.concatenate([rows[:, 1:], np.full((rows.shape[0], 1), T.FULL_ROW, rows.dtype)], 1)
    col_t = T._POPCOUNT[rows ^ below].sum(axis=1)
    holes, _, _, _ = T.features_rows(rows)
    filled = T.unpack_rows(rows)
    left = np.pad(filled, ((0, 0), (0, 0), (1, 0)), constant_values=True)[:, :, :-1]
    right = np.pad(filled, ((0, 0), (0, 0), (0, 1)), constant_values=True)[:, :, 1:]
    well = ~filled & left & right
    run = np.zeros((rows.shape[0], T.COLS), dtype=np.int64)
    wells = np.zeros(rows.shape[0], dtype=np.int64)
    for i in range(T.ROWS):
        run = np.where(well[:, i], run + 1, 0)
        wells += run.sum(axis=1)
    return (w["row_transitions"] * row_t + w["col_transitions"] * col_t
            + w["holes"] * holes + w["wells"] * wells)


@dataclass
class ExpertChoice:
    action: int
    scores: np.ndarray  # (40,) float64, -inf for infeasible first actions


def expert_scores(
    rows: np.ndarray, piece: int, next_piece: int, evaluation: str = "eltetris",
    death_penalty: float = EXPERT_DEATH_PENALTY,
) -> ExpertChoice:
    """Score the 40 first actions of ``piece`` on one board (``rows`` is ``(1, 20)``)."""
    if evaluation == "tetris":
        scores = tetris_scores(rows, piece, next_piece, death_penalty)
        return ExpertChoice(int(np.argmax(scores)), scores)
    scores = np.full(T.N_ACTIONS, -np.inf)
    first = np.flatnonzero(T.valid_mask_rows(rows, np.array([piece]))[0])
    if first.size == 0:
        return ExpertChoice(0, scores)
    n1 = first.size
    base = np.repeat(rows, n1, axis=0)
    p1 = np.full(n1, piece)
    r1, l1, over1, t1 = placement_terms(base, p1, first)
    m2 = T.valid_mask_rows(r1, np.full(n1, next_piece)) & ~over1[:, None]
    i1, a2 = np.nonzero(m2)
    r2, l2, over2, t2 = placement_terms(r1[i1], np.full(i1.size, next_piece), a2)
    if evaluation == "heuristic":
        v2 = T.heuristic_score_rows(r2, l1[i1] + l2, over2, death_penalty)
        v1_dead = T.heuristic_score_rows(r1, l1, np.ones(n1, bool), death_penalty)
    elif evaluation == "eltetris":
        v2 = t1[i1] + t2 + eltetris_board_terms(r2) - death_penalty * over2
        v1_dead = t1 + eltetris_board_terms(r1) - death_penalty
    else:
        raise ValueError(f"unknown expert evaluation {evaluation!r}")
    best = np.full((n1, T.N_ACTIONS), -np.inf)
    best[i1, a2] = v2
    v1 = best.max(axis=1)
    dead_first = ~m2.any(axis=1)
    v1[dead_first] = v1_dead[dead_first]
    scores[first] = v1
    return ExpertChoice(int(np.argmax(scores)), scores)


# --------------------------------------------------------------------------- the tetris builder
# ``tetris`` plays for points: while the stack is low it keeps one column empty as a well,
# stacks the other nine cleanly, avoids 1-3-line clears and takes the points of a tetris
# (60 for four lines against 2 for one); once the stack reaches ``high_stack`` rows it
# plays El-Tetris alone (survival). Its weights come from benchmarks/tune_teacher.py and
# live in tetris_weights.json beside this file.

TETRIS_TERMS = ("landing_height", "eroded_cells", "row_transitions", "col_transitions",
                "holes", "wells", "points", "well_cells", "small_clear", "max_height")
"""The low-stack evaluation's terms, in the order of a weight vector.

The first six are El-Tetris' (per-placement terms summed over the plan's placements) on the
board with the well column counted as filled, so the open well costs nothing; ``points``
is the game's points over the plan, ``well_cells`` the filled cells of the well column,
``small_clear`` 1 when any placement of the plan clears 1-3 lines, ``max_height`` the
tallest column outside the well."""
TETRIS_WEIGHTS_FILE = "tetris_weights.json"


@dataclass(frozen=True)
class TetrisParams:
    """One ``tetris`` evaluation: low-stack weights, mode switch, well and search depth."""

    weights: tuple[float, ...]  # in TETRIS_TERMS order
    high_stack: int = 16  # root stack height (outside the well) from which El-Tetris plays
    well_column: int = T.COLS - 1
    death: float = 1.0e4  # added to the caller's death penalty
    expectimax_plans: int = 0  # >0: best N two-piece plans continued over the 7 third pieces

    @classmethod
    def from_dict(cls, d: dict) -> TetrisParams:
        w = d["weights"]
        return cls(tuple(float(w[k]) for k in TETRIS_TERMS), int(d["high_stack"]),
                   int(d["well_column"]), float(d["death"]), int(d["expectimax_plans"]))

    def to_dict(self) -> dict:
        return {"weights": dict(zip(TETRIS_TERMS, self.weights, strict=True)),
                "high_stack": self.high_stack, "well_column": self.well_column,
                "death": self.death, "expectimax_plans": self.expectimax_plans}


_TETRIS_PARAMS: TetrisParams | None = None


def tetris_weights_path():
    """The file the shipped ``tetris`` evaluation reads (package data)."""
    from importlib import resources

    return resources.files(__package__).joinpath(TETRIS_WEIGHTS_FILE)


def tetris_params() -> TetrisParams:
    """The shipped ``tetris`` evaluation, read once from tetris_weights.json."""
    global _TETRIS_PARAMS
    if _TETRIS_PARAMS is None:
        import json
        from importlib import resources
        text = resources.files(__package__).joinpath(TETRIS_WEIGHTS_FILE).read_text()
        _TETRIS_PARAMS = TetrisParams.from_dict(json.loads(text)["evaluation"])
    return _TETRIS_PARAMS


_WALLS = 1 | (1 << (T.COLS + 1))
_INNER = T.FULL_ROW << 1


def _cumulative_wells_rows(rows: np.ndarray) -> np.ndarray:
    """El-Tetris' cumulative wells of ``(B, 20)`` row masks, on the masks themselves.

    A well cell is empty with both neighbours filled (walls count as filled); a vertical
    run of L well cells costs 1 + 2 + ... + L, i.e. every well cell counts the run's
    cells from the run's top down to itself. ``run`` holds, for k = 1, 2, ..., the cells
    that are the k-th (or deeper) cell of a run, and each step counts them."""
    walled = (rows.astype(np.int64) << 1) | _WALLS
    well = ~walled & (walled << 1) & (walled >> 1) & _INNER
    total = T._POPCOUNT[well >> 1].sum(axis=1)
    run = well
    for k in range(1, T.ROWS):
        run = run[:, 1:] & well[:, : T.ROWS - k]
        if not run.any():
            break
        total = total + T._POPCOUNT[run >> 1].sum(axis=1)
    return total


def _heights_above(rows: np.ndarray) -> np.ndarray:
    """Per row, the columns filled in it or any row above, ``(B, 20)`` masks."""
    return np.bitwise_or.accumulate(rows, axis=1)


def tetris_board_features(rows: np.ndarray, well_column: int) -> np.ndarray:
    """Board features of the low-stack evaluation, ``(B, 6)`` float64: row transitions,
    column transitions, holes and wells with the well column counted as filled, then the
    filled cells of the well column and the tallest column outside it."""
    bit = 1 << well_column
    masked = rows | bit
    row_t = _ROW_TRANSITIONS[masked].sum(axis=1)
    below = np.concatenate([masked[:, 1:], np.full((rows.shape[0], 1), T.FULL_ROW, rows.dtype)],
                           1)
    col_t = T._POPCOUNT[masked ^ below].sum(axis=1)
    covered = _heights_above(rows)  # the well column's own cells do not matter here
    holes = T._POPCOUNT[covered & ~bit].sum(axis=1) - T._POPCOUNT[rows & ~bit].sum(axis=1)
    wells = _cumulative_wells_rows(masked)
    well_cells = ((rows >> well_column) & 1).sum(axis=1)
    max_h = ((covered & ~bit) != 0).sum(axis=1)
    return np.stack([row_t, col_t, holes, wells, well_cells, max_h], axis=1).astype(np.float64)


def stack_height(rows: np.ndarray, well_column: int) -> np.ndarray:
    """Tallest column outside the well, ``(B,)``."""
    return ((_heights_above(rows) & ~(1 << well_column)) != 0).sum(axis=1)


class _Plans:
    """Plans of one, two or three placements from each of G roots, flattened.

    ``root`` is each plan's root index, ``rows`` its last board; the per-placement sums
    (landing height, eroded cells, points, any small clear) are kept as it grows."""

    def __init__(self, root, first, rows, landing, eroded, points, small, over):
        self.root, self.first, self.rows = root, first, rows
        self.landing, self.eroded, self.points, self.small = landing, eroded, points, small
        self.over = over

    @classmethod
    def start(cls, rows: np.ndarray, pieces: np.ndarray) -> _Plans:
        """Every feasible placement of ``pieces[g]`` on ``rows[g]``."""
        g, a = np.nonzero(T.valid_mask_rows(rows, pieces))
        empty = np.zeros(g.size)
        plan = cls(g, a, rows[g], empty, empty, empty, np.zeros(g.size, bool),
                   np.zeros(g.size, bool))
        return plan.extend(np.arange(g.size), pieces[g], a)

    def extend(self, parent: np.ndarray, pieces: np.ndarray, actions: np.ndarray) -> _Plans:
        """Child plans: ``parent`` plans each continued by one placement."""
        after, lines, over, lh, er = placement_parts(self.rows[parent], pieces, actions)
        return _Plans(self.root[parent], self.first[parent], after,
                      self.landing[parent] + lh, self.eroded[parent] + er,
                      self.points[parent] + T.POINTS[lines],
                      self.small[parent] | ((lines > 0) & (lines < 4)),
                      self.over[parent] | over)

    def take(self, idx: np.ndarray) -> _Plans:
        """The plans ``idx`` (repeats allowed)."""
        return _Plans(self.root[idx], self.first[idx], self.rows[idx], self.landing[idx],
                      self.eroded[idx], self.points[idx], self.small[idx], self.over[idx])

    def children(self, pieces: np.ndarray) -> tuple[np.ndarray, _Plans]:
        """Every feasible placement of ``pieces[i]`` after plan i (dead plans have none);
        returns ``(parent index, child plans)``."""
        mask = T.valid_mask_rows(self.rows, pieces) & ~self.over[:, None]
        i, a = np.nonzero(mask)
        return i, self.extend(i, pieces[i], a)

    def values(self, weights: np.ndarray, low: np.ndarray, well_column: int,
               death: np.ndarray) -> np.ndarray:
        """The evaluation of each plan: the low-stack terms with its root's ``weights``
        where ``low[root]``, El-Tetris elsewhere; minus ``death[root]`` for a dead plan."""
        v = np.empty(self.root.size)
        lo = low[self.root]
        if lo.any():
            b = tetris_board_features(self.rows[lo], well_column)
            feats = np.column_stack([self.landing[lo], self.eroded[lo], b[:, :4],
                                     self.points[lo], b[:, 4], self.small[lo], b[:, 5]])
            v[lo] = (feats * weights[self.root[lo]]).sum(axis=1)
        hi = ~lo
        if hi.any():
            w = ELTETRIS_WEIGHTS
            v[hi] = (w["landing_height"] * self.landing[hi] + w["eroded_cells"] * self.eroded[hi]
                     + eltetris_board_terms(self.rows[hi]))
        return v - death[self.root] * self.over


def _group_max(keys: np.ndarray, values: np.ndarray, n: int) -> np.ndarray:
    """``out[k] = max(values[keys == k])``, -inf where no value."""
    out = np.full(n, -np.inf)
    np.maximum.at(out, keys, values)
    return out


def tetris_scores_batch(
    rows: np.ndarray, pieces: np.ndarray, next_pieces: np.ndarray, weights: np.ndarray,
    high_stack: np.ndarray, death: np.ndarray, *, well_column: int = T.COLS - 1,
    expectimax_plans: int = 0,
) -> np.ndarray:
    """Scores of the 40 first actions on G boards at once, ``(G, 40)`` (-inf infeasible).

    ``weights (G, len(TETRIS_TERMS))``, ``high_stack (G,)`` and ``death (G,)`` are per
    board, so one call can play games of different weight vectors (the tuner does).
    A first action's score is its best two-piece plan's value; with ``expectimax_plans``
    N > 0, each board's best N plans are continued by every feasible placement of each of
    the 7 possible third pieces, the best placement per piece is averaged over the 7
    (a piece with no feasible placement counts as death) and a first action among those
    plans scores its best plan's expectation; the other feasible first actions score
    below all of them, in their two-piece order.
    """
    g_n = rows.shape[0]
    low = stack_height(rows, well_column) < high_stack
    p1 = _Plans.start(rows, pieces)
    i1, p2 = p1.children(next_pieces[p1.root])
    v2 = p2.values(weights, low, well_column, death)
    # a first placement with no second (row 0 filled, or no feasible placement of the next
    # piece: the game ends) is a plan of its own, dead
    ends = np.ones(p1.root.size, bool)
    ends[i1] = False
    p1.over = ends
    v1 = p1.values(weights, low, well_column, death)
    root = np.concatenate([p2.root, p1.root[ends]])
    first = np.concatenate([p2.first, p1.first[ends]])
    value = np.concatenate([v2, v1[ends]])
    flat = root * T.N_ACTIONS + first
    two = _group_max(flat, value, g_n * T.N_ACTIONS).reshape(g_n, T.N_ACTIONS)
    if expectimax_plans <= 0:
        return two
    # the best N plans of each root (ties: the order above)
    order = np.lexsort((-value, root))
    start = np.searchsorted(root[order], np.arange(g_n))
    rank = np.arange(order.size) - start[root[order]]
    top = order[rank < expectimax_plans]
    n2 = p2.root.size
    is_alive = top < n2
    is_alive[is_alive] = ~p2.over[top[is_alive]]
    alive = top[is_alive]
    expect = value[top].copy()  # dead plans keep their (death-penalised) value
    if alive.size:
        # each alive plan once per possible third piece, plan-major
        each = np.repeat(alive, T.N_PIECES)
        third = np.tile(np.arange(T.N_PIECES), alive.size)
        sub = p2.take(each)
        i3, p3 = sub.children(third)
        v3 = p3.values(weights, low, well_column, death)
        best = _group_max(i3, v3, each.size)
        blocked = ~np.isfinite(best)  # no placement of this piece: the game ends
        best[blocked] = value[each[blocked]] - death[p2.root[each[blocked]]]
        expect[is_alive] = best.reshape(alive.size, T.N_PIECES).mean(axis=1)
    out = _group_max(root[top] * T.N_ACTIONS + first[top], expect, g_n * T.N_ACTIONS)
    out = out.reshape(g_n, T.N_ACTIONS)
    # first actions outside the best N: below every expectation, in two-piece order
    rest = np.isfinite(two) & ~np.isfinite(out)
    if rest.any():
        floor = np.where(np.isfinite(out), out, np.inf).min(axis=1, keepdims=True)
        top_two = np.where(rest, two, -np.inf).max(axis=1, keepdims=True)
        below = floor - 1.0 - (top_two - np.where(rest, two, 0.0))  # finite where rest
        out = np.where(rest, below, out)
    return out


def tetris_scores(rows: np.ndarray, piece: int, next_piece: int, death_penalty: float,
                  params: TetrisParams | None = None) -> np.ndarray:
    """The ``tetris`` evaluation's 40 first-action scores on one board (``rows (1, 20)``)."""
    p = tetris_params() if params is None else params
    return tetris_scores_batch(
        rows, np.array([piece]), np.array([next_piece]), np.array([p.weights]),
        np.array([p.high_stack]), np.array([p.death + death_penalty]),
        well_column=p.well_column, expectimax_plans=p.expectimax_plans)[0]


def tetris_scores_among(rows: np.ndarray, pieces: np.ndarray, next_pieces: np.ndarray,
                        proposals: np.ndarray, params: TetrisParams | None = None,
                        death_penalty: float = 0.0) -> np.ndarray:
    """The ``tetris`` two-piece scores (no expectimax ply) of given first actions only.

    ``rows (R, 20)``, ``pieces (R,)``, ``next_pieces (R,)`` (-1: unknown, the one-placement
    plan is valued), ``proposals (R, n)`` action ids, -1 for none. Returns ``(R, n)``:
    each proposal's best two-piece plan's value, exactly ``tetris_scores_batch``'s score of
    that action (its ``expectimax_plans = 0`` path), -inf for -1 or infeasible proposals.
    Each row is its own root: its mode (low or high stack) is read on ``rows[r]``.
    """
    p = tetris_params() if params is None else params
    rows = np.asarray(rows, dtype=np.int32)
    pieces = np.asarray(pieces, dtype=np.int64)
    next_pieces = np.asarray(next_pieces, dtype=np.int64)
    proposals = np.asarray(proposals, dtype=np.int64)
    r_n, n = proposals.shape
    out = np.full(r_n * n, -np.inf)
    flat = proposals.reshape(-1)
    row = np.repeat(np.arange(r_n), n)
    cand = np.flatnonzero(flat >= 0)
    if cand.size:  # one mask per row, not per proposal
        cand = cand[T.valid_mask_rows(rows, pieces)[row[cand], flat[cand]]]
    if cand.size == 0:
        return out.reshape(r_n, n)
    root = row[cand]
    empty = np.zeros(cand.size)
    start = _Plans(root, flat[cand], rows[root], empty, empty, empty,
                   np.zeros(cand.size, bool), np.zeros(cand.size, bool))
    p1 = start.extend(np.arange(cand.size), pieces[root], flat[cand])
    weights = np.repeat(np.array([p.weights]), r_n, axis=0)
    low = stack_height(rows, p.well_column) < p.high_stack
    death = np.full(r_n, p.death + death_penalty)
    known = next_pieces[root] >= 0
    ends = ~known  # unknown next piece: the one-placement plan is the plan
    i2 = np.zeros(0, dtype=np.int64)
    if known.any():
        sub = np.flatnonzero(known)
        mask = T.valid_mask_rows(p1.rows[sub], next_pieces[root[sub]]) & ~p1.over[sub, None]
        j, a2 = np.nonzero(mask)
        i2 = sub[j]
        p2 = p1.extend(i2, next_pieces[root[i2]], a2)
        has_second = np.zeros(cand.size, bool)
        has_second[i2] = True
        ends |= known & ~has_second  # no place for the next piece: the game ends there
    best = np.full(cand.size, -np.inf)
    if i2.size:
        best = _group_max(i2, p2.values(weights, low, p.well_column, death), cand.size)
    if ends.any():
        one = p1.take(np.flatnonzero(ends))
        one.over = one.over | known[ends]  # a blocked next piece is a death
        best[ends] = one.values(weights, low, p.well_column, death)
    out[cand] = best
    return out.reshape(r_n, n)
