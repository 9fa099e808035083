"""The ``tetris`` expert evaluation against slow per-cell references (tests/reference.py).

The reference recomputes every term one cell at a time on list boards: El-Tetris' features
on the board with the well column filled in, the cells in the well, the tallest column
outside it, the points and the 1-3-line clears of a plan, and the search itself (two
placements, or three with the third piece averaged over all 7).
"""

from __future__ import annotations

import json
import math
from importlib import resources

import numpy as np
import pytest
import reference as ref

from difftetris_cli.game import engine as T
from difftetris_cli.game import expert as X

WELL = 9


def board_from_text(text: str) -> np.ndarray:
    """Bottom rows of a board drawn with ``#`` (filled) and ``.``; rows above are empty."""
    lines = text.split()
    board = np.zeros((20, 10), dtype=bool)
    for k, line in enumerate(lines):
        board[20 - len(lines) + k] = [ch == "#" for ch in line]
    return board


WELL_BOARD = board_from_text("""
    .#........
    ##.#......
    ###.####..
    #########.
    ########.#
    ####.####.
""")
"""An open well in column 9 with one block in it (an empty cell under it), holes in
columns 3, 4 and 8, and one-cell wells, open and covered."""

TETRIS_READY = board_from_text("""
    #########.
    #########.
    #########.
    #########.
""")
"""Four rows full but for the well: an upright I in column 9 clears all four."""

ONE_LINE = board_from_text("""
    ##........
    #########.
""")
"""The bottom row full but for the well: a piece reaching its last cell clears a single."""


def raised(board: np.ndarray, rows: int) -> np.ndarray:
    """``board`` with ``rows`` garbage rows (one gap each, never in the well) pushed under."""
    out = np.zeros_like(board)
    out[: 20 - rows] = board[rows:]
    out[20 - rows:] = True
    out[20 - rows:, 3] = False
    return out


# --------------------------------------------------------------------------- the reference
def ref_board_features(board: list[list[bool]], well: int = WELL) -> list[float]:
    """``tetris_board_features`` one cell at a time."""
    return ref.tetris_board_features(board, well)


def ref_stack(board: list[list[bool]], well: int = WELL) -> int:
    return max(h for c, h in enumerate(ref.column_heights(board)) if c != well)


def ref_plan(board: list[list[bool]], moves: list[tuple[int, int]], params: X.TetrisParams,
             low: bool, death: float, dead: bool = False) -> tuple[float, list[list[bool]], bool]:
    """Value of placing ``moves`` from ``board``: ``(value, final board, dead)``."""
    landing = eroded = points = 0.0
    small = False
    for piece, action in moves:
        landing += ref.landing_height(board, piece, action)
        eroded += ref.eroded_cells(board, piece, action)
        board, lines, over = ref.place(board, piece, action)
        points += ref.POINTS[lines]
        small = small or 1 <= lines <= 3
        dead = dead or over
    if low:
        feats = ref_board_features(board, params.well_column)
        terms = [landing, eroded, *feats[:4], points, feats[4], float(small), feats[5]]
        v = sum(w * f for w, f in zip(params.weights, terms, strict=True))
    else:
        v = ref.weighted({"landing_height": landing, "eroded_cells": eroded}
                         | ref.eltetris_board_features(board))
    return v - (death if dead else 0.0), board, dead


def ref_plans(board, piece, next_piece, params, death) -> list[tuple[int, list, float, bool]]:
    """Every two-piece plan ``(first action, moves, value, dead)`` in the search's order."""
    low = ref_stack(board, params.well_column) < params.high_stack
    out = []
    for a1 in range(40):
        if not ref.feasible(board, piece, a1):
            continue
        b1, _, over1 = ref.place(board, piece, a1)
        seconds = [a2 for a2 in range(40) if not over1 and ref.feasible(b1, next_piece, a2)]
        if not seconds:  # the game ends at the first placement
            v, _, _ = ref_plan(board, [(piece, a1)], params, low, death, dead=True)
            out.append((a1, [(piece, a1)], v, True))
        for a2 in seconds:
            moves = [(piece, a1), (next_piece, a2)]
            v, _, dead = ref_plan(board, moves, params, low, death)
            out.append((a1, moves, v, dead))
    return out


def ref_scores(board, piece, next_piece, params, death) -> list[float]:
    """The two-piece search: each first action's best plan."""
    best = [-math.inf] * 40
    for a1, _, v, _ in ref_plans(board, piece, next_piece, params, death):
        best[a1] = max(best[a1], v)
    return best


def ref_expectimax(board, piece, next_piece, params, death) -> list[float]:
    """Best ``expectimax_plans`` plans continued over the 7 third pieces, averaged."""
    low = ref_stack(board, params.well_column) < params.high_stack
    plans = ref_plans(board, piece, next_piece, params, death)
    top = sorted(range(len(plans)), key=lambda i: -plans[i][2])[: params.expectimax_plans]
    out = [-math.inf] * 40
    for i in top:
        a1, moves, v, dead = plans[i]
        if not dead:
            _, b2, _ = ref_plan(board, moves, params, low, death)
            total = 0.0
            for p3 in range(7):
                thirds = [a for a in range(40) if ref.feasible(b2, p3, a)]
                if not thirds:
                    total += v - death
                else:
                    total += max(ref_plan(board, [*moves, (p3, a)], params, low, death)[0]
                                 for a in thirds)
            v = total / 7
        out[a1] = max(out[a1], v)
    return out


def params_with(weights: dict[str, float] | None = None, **kw) -> X.TetrisParams:
    rng = np.random.default_rng(7)
    w = {k: float(rng.normal(0, 3)) for k in X.TETRIS_TERMS} if weights is None else \
        {k: weights.get(k, 0.0) for k in X.TETRIS_TERMS}
    kw.setdefault("death", 0.0)  # the tests pass the whole death cost to the call
    return X.TetrisParams(tuple(w[k] for k in X.TETRIS_TERMS), **kw)


def assert_scores(got: np.ndarray, want: list[float]) -> None:
    for a in range(40):
        if math.isinf(want[a]):
            assert got[a] == -np.inf, a
        else:
            assert got[a] == pytest.approx(want[a], rel=1e-12, abs=1e-9), a


# --------------------------------------------------------------------------- board features
def test_reference_features_by_hand():
    """The reference on WELL_BOARD against numbers counted by hand."""
    b = ref.to_lists(WELL_BOARD)
    row_t, col_t, holes, wells, well_cells, max_h = ref_board_features(b)
    # with column 9 filled in: 14 empty rows (2 each) then, from the top: .#........# (4),
    # ##.#......# (4), ###.####..# (4), #########.#->full (0), ########.## (2),
    # ####.######... (2)
    assert row_t == 28 + 4 + 4 + 4 + 0 + 2 + 2
    assert holes == 3  # column 3 in row 16, column 4 in row 19, column 8 in row 18
    assert well_cells == 1 and max_h == 6  # column 9's block in row 18; column 1
    # one-cell wells: column 0 (row 14, against the wall), 2 (row 15), 3 (row 16),
    # 4 (row 19, covered), and two in column 8 (rows 16 and 18, the filled-in well beside)
    assert wells == 6
    # columns 0-8 from the top: 1, 1, 1, 3, 3, 1, 1, 1, 3; column 9 filled in: 0
    assert col_t == 1 + 1 + 1 + 3 + 3 + 1 + 1 + 1 + 3


@pytest.mark.parametrize("board", [
    WELL_BOARD, TETRIS_READY, ONE_LINE, np.zeros((20, 10), bool),
    ref.random_play_board(1, 30), ref.random_play_board(2, 60), ref.random_play_board(3, 15),
])
def test_board_features_match_reference(board):
    got = X.tetris_board_features(T.pack_rows(board[None]), WELL)[0]
    assert got.tolist() == ref_board_features(ref.to_lists(board))
    assert X.stack_height(T.pack_rows(board[None]), WELL)[0] == ref_stack(ref.to_lists(board))


def test_well_column_is_a_parameter():
    board = ref.random_play_board(4, 40)
    for well in (0, 4):
        got = X.tetris_board_features(T.pack_rows(board[None]), well)[0]
        assert got.tolist() == ref_board_features(ref.to_lists(board), well)


# --------------------------------------------------------------------------- plan terms
def test_points_term_pays_a_tetris():
    """Points alone: the upright I down the well scores 60, then nothing more with an O."""
    p = params_with({"points": 1.0}, high_stack=16)
    got = X.tetris_scores(T.pack_rows(TETRIS_READY[None]), 0, 3, 0.0, p)
    assert got[19] == 60.0  # r=1 (upright), x=9
    assert np.isfinite(got).sum() == 17 and sorted(set(got[np.isfinite(got)])) == [0.0, 60.0]
    got = X.tetris_scores(T.pack_rows(ONE_LINE[None]), 0, 3, 0.0, p)
    assert got[19] == 2.0  # the single; the O clears nothing after it


def test_small_clear_penalty_is_gated_by_the_stack_height():
    """Small clears alone: the single costs 1 below ``high_stack``; at or above it the
    evaluation is El-Tetris' (the reference search) with no small-clear term at all."""
    p = params_with({"small_clear": -1.0}, high_stack=16)
    rows = T.pack_rows(ONE_LINE[None])
    got = X.tetris_scores(rows, 6, 6, 0.0, p)  # T then T
    # every first action has a second that clears nothing (score 0) except where the
    # first clears a line itself
    clears = [a for a in range(40) if ref.feasible(ref.to_lists(ONE_LINE), 6, a)
              and ref.place(ref.to_lists(ONE_LINE), 6, a)[1] in (1, 2, 3)]
    assert clears, "the board must offer a small clear"
    assert all(got[a] == -1.0 for a in clears)
    assert (got[np.isfinite(got)] == 0.0).sum() == np.isfinite(got).sum() - len(clears)
    high = raised(ONE_LINE, 15)  # stack 17 >= 16: El-Tetris alone
    assert ref_stack(ref.to_lists(high)) >= 16
    got = X.tetris_scores(T.pack_rows(high[None]), 6, 6, 100.0, p)
    assert_scores(got, ref.eltetris_expert_scores(ref.to_lists(high), 6, 6, 100.0))
    lower = X.TetrisParams(p.weights, high_stack=18, death=0.0)  # now the board is low
    got = X.tetris_scores(T.pack_rows(high[None]), 6, 6, 100.0, lower)
    assert_scores(got, ref_scores(ref.to_lists(high), 6, 6, lower, 100.0))


CASES = [
    (WELL_BOARD, 2, 6), (TETRIS_READY, 0, 1), (ONE_LINE, 6, 4),
    (ref.random_play_board(5, 45), 5, 0), (raised(ref.random_play_board(6, 10), 13), 1, 2),
    (raised(ref.random_play_board(7, 8), 16), 0, 3),
]


@pytest.mark.parametrize("board,piece,next_piece", CASES)
def test_two_piece_scores_match_reference(board, piece, next_piece):
    """Random weights, the small clear and the high-stack switch: every first action."""
    p = params_with(high_stack=12)
    got = X.tetris_scores(T.pack_rows(board[None]), piece, next_piece, 50.0, p)
    assert_scores(got, ref_scores(ref.to_lists(board), piece, next_piece, p, 50.0))


def tall_board() -> np.ndarray:
    """A high stack with a narrow opening: many first placements fill row 0."""
    board = np.zeros((20, 10), dtype=bool)
    board[2:20, :] = True
    board[2:20, 4:6] = False
    board[19, 4] = True
    return board


def blocked_next_board() -> np.ndarray:
    """An upright I at x = 1 leaves row 0 empty but no room for an O (the second rule)."""
    board = np.zeros((20, 10), dtype=bool)
    board[1, [3, 5, 7, 9]] = True
    board[5:20, 1] = True
    return board


@pytest.mark.parametrize("board,piece,next_piece", [(tall_board(), 0, 6),
                                                    (blocked_next_board(), 0, 3)])
def test_deaths_are_charged(board, piece, next_piece):
    """First placements that end the game (row 0 filled, or no feasible placement of the
    next piece) cost the death penalty, as in the reference."""
    p = params_with(high_stack=30)  # low mode even here
    want = ref_scores(ref.to_lists(board), piece, next_piece, p, 1.0e4)
    assert any(v < -5000 for v in want if not math.isinf(v))
    assert_scores(X.tetris_scores(T.pack_rows(board[None]), piece, next_piece, 1.0e4, p), want)


# --------------------------------------------------------------------------- expectimax
@pytest.mark.parametrize("board,piece,next_piece", [CASES[0], CASES[2], CASES[4]])
def test_expectimax_matches_reference(board, piece, next_piece):
    p = params_with(high_stack=12, expectimax_plans=3)
    got = X.tetris_scores(T.pack_rows(board[None]), piece, next_piece, 50.0, p)
    want = ref_expectimax(ref.to_lists(board), piece, next_piece, p, 50.0)
    chosen = [a for a in range(40) if not math.isinf(want[a])]
    assert 1 <= len(chosen) <= 3
    for a in chosen:
        assert got[a] == pytest.approx(want[a], rel=1e-12, abs=1e-9), a
    # the other feasible first actions rank below, in their two-piece order
    two = X.tetris_scores(T.pack_rows(board[None]), piece, next_piece, 50.0,
                          X.TetrisParams(p.weights, p.high_stack, death=0.0))
    rest = [a for a in range(40) if np.isfinite(two[a]) and a not in chosen]
    assert rest and max(got[rest]) < min(got[chosen])
    assert np.argsort(got[rest], kind="stable").tolist() == \
        np.argsort(two[rest], kind="stable").tolist()
    assert np.array_equal(np.isfinite(got), np.isfinite(two))


def test_blocked_third_piece_counts_as_death():
    """Cells in row 1 at every odd column block the O (and most pieces) at the top; two I
    pieces cannot clear a line here, so every plan keeps them and averages a death into
    its expectation. All plans are continued, so every first action is compared."""
    board = np.zeros((20, 10), dtype=bool)
    board[1, 1::2] = True
    board[10:20, 3:] = True  # a gap three columns wide: no line for two I pieces
    lists = ref.to_lists(board)
    p = params_with(high_stack=30, expectimax_plans=10_000)
    plans = [m for _, m, _, dead in ref_plans(lists, 0, 0, p, 1.0e3) if not dead]
    blocked = 0
    for moves in plans:
        b2 = lists
        for piece, action in moves:
            b2 = ref.place(b2, piece, action)[0]
        blocked += not any(ref.valid_actions(b2, 3))
    assert plans and blocked == len(plans)
    got = X.tetris_scores(T.pack_rows(board[None]), 0, 0, 1.0e3, p)
    assert_scores(got, ref_expectimax(lists, 0, 0, p, 1.0e3))


# --------------------------------------------------------------------------- batch and shipped
def test_batch_uses_each_boards_own_weights():
    """One batched call over boards with different weights equals one call per board."""
    boards = [WELL_BOARD, ref.random_play_board(8, 30), ONE_LINE,
              raised(ref.random_play_board(9, 5), 14)]
    rng = np.random.default_rng(3)
    params = [X.TetrisParams(tuple(rng.normal(0, 3, len(X.TETRIS_TERMS))), int(h), WELL,
                             float(d), 4) for h, d in zip((10, 16, 3, 18), (1.0, 10.0, 1e3, 0.0),
                                                          strict=True)]
    pieces, nexts = np.array([0, 3, 6, 2]), np.array([1, 5, 6, 0])
    got = X.tetris_scores_batch(
        T.pack_rows(np.stack(boards)), pieces, nexts, np.array([p.weights for p in params]),
        np.array([p.high_stack for p in params]), np.array([p.death for p in params]),
        well_column=WELL, expectimax_plans=4)
    for g, p in enumerate(params):
        one = X.tetris_scores(T.pack_rows(boards[g][None]), int(pieces[g]), int(nexts[g]), 0.0, p)
        assert np.array_equal(got[g], one), g


def test_shipped_weights_load_and_play():
    """The packaged JSON names every term; the evaluation plays a legal game for points."""
    doc = json.loads(resources.files("difftetris_cli.game").joinpath(
        X.TETRIS_WEIGHTS_FILE).read_text())
    assert set(doc["evaluation"]["weights"]) == set(X.TETRIS_TERMS)
    assert "tetris" in X.EXPERT_EVALS
    game = T.TetrisGame(0, 0, max_steps=120)
    while not game.done:
        choice = X.expert_scores(game.rows, game.piece, game.next_piece, "tetris", 100.0)
        assert np.array_equal(np.isfinite(choice.scores), game.valid_actions())
        game.step(choice.action)
    assert game.termination == "max_steps" and game.score > 0


def test_dataset_metadata_names_the_search_and_the_weights():
    import hashlib

    from difftetris_cli.game.dataset import GenDataConfig, expert_meta
    from difftetris_cli.game.expert import tetris_params, tetris_weights_path

    meta = expert_meta(GenDataConfig(expert_eval="tetris"))
    assert meta["weights_sha256"] == hashlib.sha256(
        tetris_weights_path().read_bytes()).hexdigest()
    assert ("expectimax" in meta["search"]) == (tetris_params().expectimax_plans > 0)
    plain = expert_meta(GenDataConfig(expert_eval="eltetris"))
    assert plain == {"search": "two-piece", "evaluation": "eltetris",
                     "death_penalty": GenDataConfig().death_penalty}
