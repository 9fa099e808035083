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

from ..errors import UserError
from . import engine as T
from . import kernels as K

ELTETRIS_WEIGHTS = {
    "landing_height": -4.500158825082766,
    "eroded_cells": 3.4181268101392694,
    "row_transitions": -3.2178882868487753,
    "col_transitions": -9.348695305445199,
    "holes": -7.899265427351652,
    "wells": -3.3855972247263626,
}
_ELTETRIS_VECTOR = np.array([ELTETRIS_WEIGHTS[k] for k in (
    "landing_height", "eroded_cells", "row_transitions", "col_transitions", "holes", "wells")])
"""El-Tetris' weights in the order ``kernels.children_best`` reads them."""
EXPERT_EVALS = ("eltetris", "heuristic", "tetris")
DEFAULT_EXPERT_EVAL = "eltetris"
"""El-Tetris reaches the 2000 cap in 20/20 episodes, the section-2 score in 15/20 (docs)."""
EXPERT_DEATH_PENALTY = 1.0e4


def placement_parts(
    rows: np.ndarray, pieces: np.ndarray, actions: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Place and return ``(rows_after, lines, game_over, landing_height, eroded_cells)``.

    The drop, lock and clear of ``engine.place_rows`` (the same boards, lines and game
    overs) with the landing height and the eroded cells (lines cleared x the piece's cells
    in them), one board at a time in ``kernels.place``. The actions must be feasible."""
    return K.place(np.asarray(rows), np.asarray(pieces, dtype=np.int64),
                   np.asarray(actions, dtype=np.int64))


def placement_terms(
    rows: np.ndarray, pieces: np.ndarray, actions: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Place and return ``(rows_after, lines, game_over, landing_height + eroded term)``."""
    after, lines, over, landing_height, eroded = placement_parts(rows, pieces, actions)
    w = ELTETRIS_WEIGHTS
    term = w["landing_height"] * landing_height + w["eroded_cells"] * eroded
    return after, lines, over, term


def eltetris_board_terms(rows: np.ndarray) -> np.ndarray:
    """Board part of the El-Tetris evaluation, ``(B,)``: its weighted row and column
    transitions, holes and cumulative wells (``kernels.eltetris_features``)."""
    w = ELTETRIS_WEIGHTS
    f = K.eltetris_features(np.asarray(rows))
    return (w["row_transitions"] * f[:, 0] + w["col_transitions"] * f[:, 1]
            + w["holes"] * f[:, 2] + w["wells"] * f[:, 3])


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
SURFACE_TERMS = ("misfits", "bumpiness", "height_excess_sq", "well_garbage", "ready_deficit",
                 "ready_rows")
"""Optional low-stack terms of the last board (``kernels.surface_features``): the pieces of
J, L, O, S, Z, T with no clean fit outside the well, bumpiness outside the well, the squared
excess of the tallest column over 8 rows, the rows of the well's open run holding a covered
hole, the rows a vertical I in the well would leave uncleared (4 minus the ready rows) and
the rows ready for a tetris. They are added (left to right, after the ten terms' sum) only
where a weights file gives them (``surface_weights``); the shipped file gives none."""
TETRIS_WEIGHTS_FILE = "tetris_weights.json"


@dataclass(frozen=True)
class TetrisParams:
    """One ``tetris`` evaluation: low-stack weights, mode switch, well and search depth."""

    weights: tuple[float, ...]  # in TETRIS_TERMS order
    high_stack: int = 16  # root stack height (outside the well) from which El-Tetris plays
    well_column: int = T.COLS - 1
    death: float = 1.0e4  # added to the caller's death penalty
    expectimax_plans: int = 0  # >0: best N two-piece plans continued over the 7 third pieces
    surface: tuple[float, ...] = ()  # SURFACE_TERMS weights; () for none (all zero: none)
    # the guard band: from ``guard_stack`` rows (0: no band) up to ``high_stack`` the
    # low-stack evaluation is played with these weights instead (the well kept open, the
    # stack's risk priced), El-Tetris only from ``high_stack``
    guard_stack: int = 0
    guard_weights: tuple[float, ...] = ()  # TETRIS_TERMS order
    guard_surface: tuple[float, ...] = ()  # SURFACE_TERMS order; () for none

    def __post_init__(self):
        if not any(self.surface):
            object.__setattr__(self, "surface", ())
        if not any(self.guard_surface):
            object.__setattr__(self, "guard_surface", ())

    @classmethod
    def from_dict(cls, d: dict) -> TetrisParams:
        w = d["weights"]
        sw = d.get("surface_weights") or {}
        _known(sw, SURFACE_TERMS, "surface terms")
        weights = tuple(float(w[k]) for k in TETRIS_TERMS)
        surface = tuple(float(sw.get(k, 0.0)) for k in SURFACE_TERMS)
        guard = d.get("guard")
        band = {}
        if guard is not None:
            # the band's weights are the low-stack ones with the file's changes
            gw, gs = guard.get("weights") or {}, guard.get("surface_weights") or {}
            _known(gw, TETRIS_TERMS, "guard terms")
            _known(gs, SURFACE_TERMS, "guard surface terms")
            base = dict(zip(TETRIS_TERMS, weights, strict=True))
            base_s = dict(zip(SURFACE_TERMS, surface, strict=True))
            band = {"guard_stack": int(guard["stack"]),
                    "guard_weights": tuple(float(gw.get(k, base[k])) for k in TETRIS_TERMS),
                    "guard_surface": tuple(float(gs.get(k, base_s[k])) for k in SURFACE_TERMS)}
            if not 0 < band["guard_stack"] < int(d["high_stack"]):
                raise ValueError(f"guard stack {band['guard_stack']} is not between 1 and "
                                 f"high_stack - 1 ({int(d['high_stack']) - 1})")
        return cls(weights, int(d["high_stack"]), int(d["well_column"]), float(d["death"]),
                   int(d["expectimax_plans"]), surface, **band)

    def to_dict(self) -> dict:
        d = {"weights": dict(zip(TETRIS_TERMS, self.weights, strict=True)),
             "high_stack": self.high_stack, "well_column": self.well_column,
             "death": self.death, "expectimax_plans": self.expectimax_plans}
        if self.surface:
            d["surface_weights"] = dict(zip(SURFACE_TERMS, self.surface, strict=True))
        if self.guard_stack:
            d["guard"] = {"stack": self.guard_stack,
                          "weights": dict(zip(TETRIS_TERMS, self.guard_weights, strict=True))}
            if self.guard_surface:
                d["guard"]["surface_weights"] = dict(zip(SURFACE_TERMS, self.guard_surface,
                                                         strict=True))
        return d

    def surface_rows(self, n: int) -> np.ndarray | None:
        """The surface weights once per root, ``(n, 6)``; None where there are none (the
        evaluation's surface argument)."""
        return np.repeat(np.array([self.surface]), n, axis=0) if self.surface else None

    def root_arrays(self, rows: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
        """``_Plans.values``' per-root ``(weights (G, 10), low (G,), surface (G, 6) or
        None)`` for the root boards ``rows (G, 20)``: the mode is read on each root's stack
        height (outside the well), the guard band's roots get its weights."""
        rows = np.asarray(rows).reshape(-1, T.ROWS)
        g_n = rows.shape[0]
        stack = stack_height(rows, self.well_column)
        low = stack < self.high_stack
        weights = np.repeat(np.array([self.weights]), g_n, axis=0)
        surface = self.surface_rows(g_n)
        if self.guard_stack:
            band = low & (stack >= self.guard_stack)
            weights[band] = self.guard_weights
            if self.guard_surface and surface is None:
                surface = np.zeros((g_n, len(SURFACE_TERMS)))
            if surface is not None:
                surface[band] = self.guard_surface or 0.0
        return weights, low, surface


def _known(given: dict, terms: tuple[str, ...], what: str) -> None:
    """``KeyError`` naming the keys of ``given`` that are not ``terms``."""
    unknown = sorted(set(given) - set(terms))
    if unknown:
        raise KeyError(f"unknown {what} {unknown}")


_TETRIS_PARAMS: TetrisParams | None = None


def tetris_weights_path():
    """The file the shipped ``tetris`` evaluation reads (package data)."""
    from importlib import resources

    return resources.files(__package__).joinpath(TETRIS_WEIGHTS_FILE)


def tetris_params() -> TetrisParams:
    """The process' ``tetris`` evaluation: the shipped tetris_weights.json (read once),
    unless ``use_tetris_weights`` chose another file."""
    global _TETRIS_PARAMS
    if _TETRIS_PARAMS is None:
        _TETRIS_PARAMS = parse_tetris_weights(tetris_weights_path().read_text())
    return _TETRIS_PARAMS


def parse_tetris_weights(text: str) -> TetrisParams:
    """The evaluation of a weights file's text (``{"evaluation": {"weights": {...},
    "high_stack", "well_column", "death", "expectimax_plans"}}``, as tetris_weights.json
    and ``benchmarks/tune_teacher.py --out`` write it); ``ValueError`` if it is not one."""
    import json

    try:
        params = TetrisParams.from_dict(json.loads(text)["evaluation"])
    except (ValueError, KeyError, TypeError) as e:
        raise ValueError(f"not a tetris evaluation weights file ({type(e).__name__}: {e})"
                         ) from None
    if not 0 <= params.well_column < T.COLS:
        raise ValueError(f"well_column {params.well_column} is not a column (0-{T.COLS - 1})")
    return params


SHIPPED_TETRIS_WEIGHTS = {"surface": "tetris_surface_weights.json",
                          "surface-tall": "tetris_surface_tall_weights.json",
                          "band": "tetris_band_weights.json",
                          "fitted": "tetris_fitted_weights.json",
                          "fitted-fast": "tetris_fitted_fast_weights.json"}
"""Other evaluations shipped beside tetris_weights.json, by the name ``--tetris-weights``
takes: ``surface`` is the shipped weights with the surface terms' ready rows paid, holes
costing more and the survival mode from 13 rows (docs/horizon.md section 9);
``surface-tall`` is ``surface`` with the survival mode from 15 rows, for ``--tail search``
(docs/horizon.md section 10); ``band`` is ``surface`` below 12 rows, a guard band tuned at
the cap (``benchmarks/tune_teacher.py --band``) at 12 and 13 rows, El-Tetris from 14
(docs/horizon.md section 13); ``fitted`` is a value in points fitted on rollouts of the
``surface`` teacher (``benchmarks/fitted_value.py``: the plan's points plus the fitted board
terms, no per-placement terms, ``surface``'s survival mode; docs/horizon.md section 15);
``fitted-fast`` is the same fit on the same rollouts without the three terms of the column
heights (misfits, bumpiness, height excess: ``fitted_value.py --drop``), so the search
counts its children from their plan's figures and decides at ``surface``'s cost
(docs/horizon.md section 16)."""


def tetris_weights_file(name_or_path: str) -> str:
    """The file of a shipped evaluation's name (``SHIPPED_TETRIS_WEIGHTS``) or a path."""
    if name_or_path in SHIPPED_TETRIS_WEIGHTS:
        from importlib import resources

        return str(resources.files(__package__).joinpath(SHIPPED_TETRIS_WEIGHTS[name_or_path]))
    return name_or_path


class TetrisWeightsError(UserError):
    """A ``--tetris-weights`` value that names no readable weights file."""


def checked_tetris_weights_file(name_or_path: str):
    """The ``Path`` of a ``--tetris-weights`` value that names a readable weights file; a
    one-line ``TetrisWeightsError`` where it does not exist, is a directory or is not one (eval and
    bench check the option with this)."""
    from pathlib import Path

    p = Path(tetris_weights_file(name_or_path))
    if not p.is_file():
        raise TetrisWeightsError(f"tetris evaluation weights {name_or_path} "
                        f"{'is a directory' if p.is_dir() else 'does not exist'}")
    try:
        parse_tetris_weights(p.read_text())
    except (OSError, ValueError, UnicodeDecodeError) as e:
        raise TetrisWeightsError(f"tetris evaluation weights {name_or_path}: {e}") from None
    return p


def use_tetris_weights(path: str | None) -> TetrisParams:
    """Make ``path``'s evaluation (a file, a ``SHIPPED_TETRIS_WEIGHTS`` name, or None for
    tetris_weights.json) the process' ``tetris`` evaluation,
    the one the teacher, ``--rerank score`` and the rollout tail play by; returns it."""
    global _TETRIS_PARAMS
    if path is None:
        _TETRIS_PARAMS = None
        return tetris_params()
    from pathlib import Path

    _TETRIS_PARAMS = parse_tetris_weights(Path(tetris_weights_file(path)).read_text())
    return _TETRIS_PARAMS


def _heights_above(rows: np.ndarray) -> np.ndarray:
    """Per row, the columns filled in it or any row above, ``(B, 20)`` masks."""
    return np.bitwise_or.accumulate(rows, axis=1)


def tetris_board_features(rows: np.ndarray, well_column: int) -> np.ndarray:
    """Board features of the low-stack evaluation, ``(B, 6)`` float64: row transitions,
    column transitions, holes and wells with the well column counted as filled, then the
    filled cells of the well column and the tallest column outside it
    (``kernels.tetris_features``)."""
    return K.tetris_features(np.asarray(rows), int(well_column)).astype(np.float64)


def surface_values(rows: np.ndarray, well_column: int, surface: np.ndarray) -> np.ndarray:
    """The weighted surface terms of each board, ``(B,)``: ``surface (B, 6)`` per board,
    summed left to right as ``kernels.children_best`` sums them (``kernels.surface_weighted``:
    a term of zero weight is not computed, the sum is the same bit for bit)."""
    return K.surface_weighted(np.asarray(rows), int(well_column),
                              np.ascontiguousarray(surface, dtype=np.float64))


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
        g_n = rows.shape[0]
        zeros = np.zeros(g_n)
        roots = cls(np.arange(g_n), np.zeros(g_n, dtype=np.int64), rows, zeros, zeros, zeros,
                    np.zeros(g_n, bool), np.zeros(g_n, bool))
        _, a, plans = roots._expand(pieces)
        plans.first = a
        return plans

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
        i, _, child = self._expand(pieces)
        return i, child

    def _expand(self, pieces: np.ndarray) -> tuple[np.ndarray, np.ndarray, _Plans]:
        """``children``, and each child's action: ``extend`` of every feasible placement
        (``kernels.expand``: the mask's ``np.nonzero`` order, ``placement_parts``' boards)."""
        i, a, after, lines, over, lh, er = K.expand(
            np.asarray(self.rows), np.asarray(pieces, dtype=np.int64),
            np.asarray(self.over, dtype=bool))
        child = _Plans(self.root[i], self.first[i], after.astype(self.rows.dtype, copy=False),
                       self.landing[i] + lh, self.eroded[i] + er,
                       self.points[i] + T.POINTS[lines],
                       self.small[i] | ((lines > 0) & (lines < 4)), self.over[i] | over)
        return i, a, child

    def _kernel_args(self, pieces, weights, low, well_column, death, surface) -> tuple:
        """The arguments of ``kernels.children_best`` / ``children_top`` for these plans."""
        surface, has = _surface_args(surface, low.shape[0])
        return (np.asarray(self.rows), np.asarray(pieces, dtype=np.int64),
                np.asarray(self.over, dtype=bool), np.asarray(self.landing, dtype=np.float64),
                np.asarray(self.eroded, dtype=np.float64),
                np.asarray(self.points, dtype=np.float64), np.asarray(self.small, dtype=bool),
                np.asarray(self.root, dtype=np.int64),
                np.ascontiguousarray(weights, dtype=np.float64), np.asarray(low, dtype=bool),
                np.asarray(death, dtype=np.float64), int(well_column), _ELTETRIS_VECTOR,
                surface, has)

    def children_best(self, pieces: np.ndarray, weights: np.ndarray, low: np.ndarray,
                      well_column: int, death: np.ndarray,
                      surface: np.ndarray | None = None) -> np.ndarray:
        """``max`` of ``values`` over ``children(pieces)`` per plan, ``(n,)`` (-inf where a
        plan has no child), without building the children (``kernels.children_best``)."""
        return K.children_best(*self._kernel_args(pieces, weights, low, well_column, death,
                                                  surface))

    def children_top(self, pieces: np.ndarray, width: int, weights: np.ndarray,
                     low: np.ndarray, well_column: int, death: np.ndarray,
                     surface: np.ndarray | None = None
                     ) -> tuple[np.ndarray, _Plans, np.ndarray]:
        """``(parent, child plans, values)`` of each plan's ``width`` best children by
        ``values``, grouped by plan, best first, ties to the lower action: the children
        ``children(pieces)`` would build, valued, then the ``width`` best of each plan picked
        (``kernels.children_top``; only the kept children are built)."""
        i, _, after, land, ero, pts, small, over, v = K.children_top(
            *self._kernel_args(pieces, weights, low, well_column, death, surface), int(width))
        child = _Plans(self.root[i], self.first[i], after.astype(self.rows.dtype, copy=False),
                       land, ero, pts, small, self.over[i] | over)
        return i, child, v

    def values(self, weights: np.ndarray, low: np.ndarray, well_column: int,
               death: np.ndarray, surface: np.ndarray | None = None) -> np.ndarray:
        """The evaluation of each plan: the low-stack terms with its root's ``weights``
        where ``low[root]`` (plus its root's ``surface (G, 6)`` terms where they are not all
        zero), El-Tetris elsewhere; minus ``death[root]`` for a dead plan."""
        v = np.empty(self.root.size)
        lo = low[self.root]
        if lo.any():
            b = tetris_board_features(self.rows[lo], well_column)
            feats = np.column_stack([self.landing[lo], self.eroded[lo], b[:, :4],
                                     self.points[lo], b[:, 4], self.small[lo], b[:, 5]])
            v[lo] = (feats * weights[self.root[lo]]).sum(axis=1)
            if surface is not None:
                surface, has = _surface_args(surface, low.shape[0])
                on = np.flatnonzero(lo)[has[self.root[lo]]]
                if on.size:
                    v[on] = v[on] + surface_values(self.rows[on], well_column,
                                                   surface[self.root[on]])
        hi = ~lo
        if hi.any():
            w = ELTETRIS_WEIGHTS
            v[hi] = (w["landing_height"] * self.landing[hi] + w["eroded_cells"] * self.eroded[hi]
                     + eltetris_board_terms(self.rows[hi]))
        return v - death[self.root] * self.over


def _surface_args(surface: np.ndarray | None, g_n: int) -> tuple[np.ndarray, np.ndarray]:
    """``(surface (G, 6) float64, has (G,) bool)``: each root's surface weights and whether
    any is non-zero (``None``: none for every root)."""
    if surface is None:
        return np.zeros((g_n, len(SURFACE_TERMS))), np.zeros(g_n, dtype=bool)
    surface = np.ascontiguousarray(surface, dtype=np.float64).reshape(g_n, len(SURFACE_TERMS))
    return surface, (surface != 0.0).any(axis=1)


def _group_max(keys: np.ndarray, values: np.ndarray, n: int) -> np.ndarray:
    """``out[k] = max(values[keys == k])``, -inf where no value."""
    out = np.full(n, -np.inf)
    np.maximum.at(out, keys, values)
    return out


def tetris_scores_batch(
    rows: np.ndarray, pieces: np.ndarray, next_pieces: np.ndarray, weights: np.ndarray,
    high_stack: np.ndarray, death: np.ndarray, *, well_column: int = T.COLS - 1,
    expectimax_plans: int = 0, surface: np.ndarray | None = None,
) -> np.ndarray:
    """Scores of the 40 first actions on G boards at once, ``(G, 40)`` (-inf infeasible).

    ``weights (G, len(TETRIS_TERMS))``, ``high_stack (G,)``, ``death (G,)`` and
    ``surface (G, len(SURFACE_TERMS))`` (None: no surface terms) are per board, so one
    call can play games of different weight vectors (the tuner does).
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
    v2 = p2.values(weights, low, well_column, death, surface)
    # a first placement with no second (row 0 filled, or no feasible placement of the next
    # piece: the game ends) is a plan of its own, dead
    ends = np.ones(p1.root.size, bool)
    ends[i1] = False
    p1.over = ends
    v1 = p1.values(weights, low, well_column, death, surface)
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
        best = p2.take(each).children_best(third, weights, low, well_column, death, surface)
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
    weights, _, surface = p.root_arrays(rows)
    return tetris_scores_batch(
        rows, np.array([piece]), np.array([next_piece]), weights,
        np.array([p.high_stack]), np.array([p.death + death_penalty]),
        well_column=p.well_column, expectimax_plans=p.expectimax_plans,
        surface=surface)[0]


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
    weights, low, surface = p.root_arrays(rows)
    death = np.full(r_n, p.death + death_penalty)
    known = next_pieces[root] >= 0
    ends = ~known  # unknown next piece: the one-placement plan is the plan
    best = np.full(cand.size, -np.inf)
    if known.any():  # each plan's best second placement (none: the game ends there)
        sub = np.flatnonzero(known)
        best[sub] = p1.take(sub).children_best(next_pieces[root[sub]], weights, low,
                                               p.well_column, death, surface)
        ends |= known & ~np.isfinite(best)
    if ends.any():
        one = p1.take(np.flatnonzero(ends))
        one.over = one.over | known[ends]  # a blocked next piece is a death
        best[ends] = one.values(weights, low, p.well_column, death, surface)
    out[cand] = best
    return out.reshape(r_n, n)
