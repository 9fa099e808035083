"""The two-piece expert (DESIGN §3) against a brute-force search over the reference engine."""

from __future__ import annotations

import math

import numpy as np
import pytest
import reference as ref

from difftetris_cli.game import engine as T
from difftetris_cli.game.expert import expert_scores


def tall_board() -> np.ndarray:
    """High stack with a narrow opening: many first actions die (both rules)."""
    board = np.zeros((20, 10), dtype=bool)
    board[2:20, :] = True
    board[2:20, 4] = False
    board[2:20, 5] = False
    board[19, 4] = True
    return board


def blocked_next_board() -> np.ndarray:
    """A vertical I at x = 1 leaves row 0 empty but no room for an O (second death rule)."""
    board = np.zeros((20, 10), dtype=bool)
    board[1, [3, 5, 7, 9]] = True
    board[5:20, 1] = True
    return board


CASES = [
    (ref.random_play_board(1, 12), 2, 6, 100.0),
    (ref.random_play_board(2, 25), 0, 3, 100.0),
    (ref.random_play_board(3, 40), 6, 1, 100.0),
    (ref.random_play_board(4, 8), 4, 5, 7.0),
    (np.zeros((20, 10), dtype=bool), 3, 3, 100.0),
    (tall_board(), 0, 6, 100.0),
    (tall_board(), 3, 0, 100.0),
    (blocked_next_board(), 0, 3, 100.0),
]


@pytest.mark.parametrize("board,piece,next_piece,penalty", CASES)
def test_expert_scores_match_brute_force(board, piece, next_piece, penalty):
    want = ref.expert_scores(ref.to_lists(board), piece, next_piece, penalty)
    choice = expert_scores(T.pack_rows(board[None]), piece, next_piece, "heuristic", penalty)
    got = choice.scores
    assert got.shape == (40,)
    for a in range(40):
        if math.isinf(want[a]):
            assert got[a] == -np.inf, a
        else:
            assert abs(got[a] - want[a]) < 1e-9, (a, got[a], want[a])
    best = max(want)
    ties = [a for a in range(40) if want[a] >= best - 1e-9]
    assert choice.action == ties[0]  # argmax, ties to the lowest action id
    assert choice.action == int(np.argmax(got))


def test_tall_board_has_deaths_and_infeasible_actions():
    """The death cases of the brute force are really exercised."""
    want = ref.expert_scores(ref.to_lists(tall_board()), 0, 6)
    finite = [v for v in want if not math.isinf(v)]
    assert any(math.isinf(v) for v in want)
    assert any(v < -50 for v in finite) and any(v > -50 for v in finite)


def test_second_death_rule_is_exercised():
    board = ref.to_lists(blocked_next_board())
    after, _, over = ref.place(board, 0, 11)
    assert not over and not any(ref.valid_actions(after, 3))
    want = ref.expert_scores(board, 0, 3)
    assert want[11] == pytest.approx(ref.heuristic_score(after, 0, True))


def test_ties_go_to_the_lowest_action_id():
    """On the empty board with O then O, mirror-image plans tie; the lowest id wins."""
    choice = expert_scores(np.zeros((1, 20), np.int32), 3, 3, "heuristic", 100.0)
    best = choice.scores.max()
    tied = np.flatnonzero(choice.scores == best)
    assert tied.size > 1
    assert choice.action == tied[0]


def test_no_feasible_action_scores_all_minus_inf():
    board = np.zeros((20, 10), dtype=bool)
    board[0, 1::2] = True  # no O fits in the top two rows
    choice = expert_scores(T.pack_rows(board[None]), 3, 0, "heuristic", 100.0)
    assert np.all(choice.scores == -np.inf)


@pytest.mark.parametrize("evaluation", ["heuristic", "eltetris"])
def test_expert_episode_survives_300_placements(evaluation):
    game = T.TetrisGame(0, 0, max_steps=300)
    while not game.done:
        choice = expert_scores(game.rows, game.piece, game.next_piece, evaluation,
                               100.0 if evaluation == "heuristic" else 1.0e4)
        assert game.valid_actions()[choice.action]
        assert np.array_equal(np.isfinite(choice.scores), game.valid_actions())
        game.step(choice.action)
    assert game.termination == "max_steps" and game.steps == 300
    assert game.score > 0


# --------------------------------------------------------------------------- El-Tetris features
# The six features are checked one at a time: game/expert.py reads ELTETRIS_WEIGHTS when
# it is called, so a weight table with a single 1.0 makes its terms return one feature.

FEATURES = ("landing_height", "eroded_cells", "row_transitions", "col_transitions", "holes",
            "wells")


def code_feature(monkeypatch, name: str):
    """Make game/expert.py's terms equal to the feature ``name`` alone."""
    from difftetris_cli.game import expert
    monkeypatch.setattr(expert, "ELTETRIS_WEIGHTS", {k: float(k == name) for k in FEATURES})
    return expert


def code_board_features(monkeypatch, board: np.ndarray) -> dict[str, float]:
    out = {}
    for name in ("row_transitions", "col_transitions", "holes", "wells"):
        expert = code_feature(monkeypatch, name)
        out[name] = float(expert.eltetris_board_terms(T.pack_rows(board[None]))[0])
    return out


def code_placement_features(monkeypatch, board: np.ndarray, piece: int, actions: np.ndarray
                            ) -> dict[str, np.ndarray]:
    rows = np.repeat(T.pack_rows(board[None]), len(actions), axis=0)
    pieces = np.full(len(actions), piece)
    out = {}
    for name in ("landing_height", "eroded_cells"):
        expert = code_feature(monkeypatch, name)
        out[name] = expert.placement_terms(rows, pieces, np.asarray(actions))[3]
    return out


def board_from_text(text: str) -> np.ndarray:
    """Bottom rows of a board drawn with ``#`` (filled) and ``.``; rows above are empty."""
    lines = text.split()
    board = np.zeros((20, 10), dtype=bool)
    for k, line in enumerate(lines):
        board[20 - len(lines) + k] = [ch == "#" for ch in line]
    return board


WELLS_BOARD = board_from_text("""
    ........#.
    .#########
    .#########
    .#########
    .####.####
""")
"""A well of depth 4 against the left wall, a covered one-cell well (also a hole) in
column 5, and a one-cell well against the right wall on top of the stack."""

TWO_LINES_BOARD = board_from_text("""
    ..########
    ..########
""")


def test_reference_features_by_hand():
    """The reference against numbers counted by hand (so the reference itself is right)."""
    empty = ref.to_lists(np.zeros((20, 10), dtype=bool))
    # empty rows: two wall/cell changes each; columns: only the floor change
    assert ref.eltetris_board_features(empty) == {
        "row_transitions": 40, "col_transitions": 10, "holes": 0, "wells": 0}
    board = ref.to_lists(WELLS_BOARD)
    # rows 0-14 empty (2 each) + row 15 (4) + rows 16-18 (2 each) + row 19 (4)
    assert ref.row_transitions(board) == 30 + 4 + 6 + 4
    # col 0: floor 1; cols 1-4, 6, 7, 8, 9: top of stack 1 each; col 5: 3 (top, hole, floor)
    assert ref.column_transitions(board) == 1 + 8 + 3
    assert ref.holes(board) == 1
    assert ref.cumulative_wells(board) == (1 + 2 + 3 + 4) + 1 + 1
    # flat I on the floor: height 1; O: rows of height 1 and 2; upright I: 1..4
    assert ref.landing_height(empty, 0, 0) == 1.0
    assert ref.landing_height(empty, 3, 0) == 1.5
    assert ref.landing_height(empty, 0, 10) == 2.5
    # upright I down the left well: 3 of its 4 cells complete rows 16-18 -> 3 lines x 3
    assert ref.landing_height(board, 0, 10) == 2.5
    assert ref.eroded_cells(board, 0, 10) == 9
    # O into the two-wide gap: 2 lines x 4 cells
    assert ref.eroded_cells(ref.to_lists(TWO_LINES_BOARD), 3, 0) == 8
    assert ref.eroded_cells(empty, 0, 0) == 0


def test_code_features_by_hand(monkeypatch):
    """Each of the six features of game/expert.py on the hand-counted boards."""
    assert code_board_features(monkeypatch, np.zeros((20, 10), dtype=bool)) == {
        "row_transitions": 40, "col_transitions": 10, "holes": 0, "wells": 0}
    assert code_board_features(monkeypatch, WELLS_BOARD) == {
        "row_transitions": 44, "col_transitions": 12, "holes": 1, "wells": 12}
    empty = np.zeros((20, 10), dtype=bool)
    got = code_placement_features(monkeypatch, empty, 0, np.array([0, 10]))
    assert got["landing_height"].tolist() == [1.0, 2.5]
    assert got["eroded_cells"].tolist() == [0, 0]
    assert code_placement_features(monkeypatch, empty, 3, np.array([0]))["landing_height"] == 1.5
    got = code_placement_features(monkeypatch, WELLS_BOARD, 0, np.array([10]))
    assert got["landing_height"].tolist() == [2.5]
    assert got["eroded_cells"].tolist() == [9]
    got = code_placement_features(monkeypatch, TWO_LINES_BOARD, 3, np.array([0]))
    assert got["landing_height"].tolist() == [1.5]
    assert got["eroded_cells"].tolist() == [8]


def random_stack(rng: np.random.Generator) -> np.ndarray:
    """A rough stack: random column tops with cells below them mostly filled, and a band of
    up to four rows full but for a one- or two-wide gap, usually open from above (so the
    placements clear one to four lines, with pieces partly inside and outside the band)."""
    board = np.zeros((20, 10), dtype=bool)
    heights = rng.integers(0, int(rng.integers(1, 17)), size=10)
    for c in range(10):
        board[20 - heights[c]:, c] = rng.random(heights[c]) < 0.85
    band = int(rng.integers(1, 5))
    bottom = int(rng.integers(19 - 6, 20))
    gap = int(rng.integers(0, 9))
    width = int(rng.integers(1, 3))
    board[bottom - band + 1:bottom + 1] = True
    board[bottom - band + 1:bottom + 1, gap:gap + width] = False
    if rng.random() < 0.8:
        board[:bottom - band + 1, gap:gap + width] = False
    board[:4] = False
    return board


def random_boards() -> list[np.ndarray]:
    """Boards of random play, rough random stacks, and uniformly random cells."""
    rng = np.random.default_rng(20)
    boards = [ref.random_play_board(seed, int(n)) for seed, n in
              zip(range(100, 130), rng.integers(5, 60, size=30), strict=True)]
    boards += [random_stack(rng) for _ in range(60)]
    boards += [rng.random((20, 10)) < rng.uniform(0.1, 0.9) for _ in range(30)]
    return boards


def test_board_features_match_reference_on_random_boards(monkeypatch):
    boards = random_boards()
    for k, board in enumerate(boards):
        want = ref.eltetris_board_features(ref.to_lists(board))
        assert code_board_features(monkeypatch, board) == want, k
    # the boards exercise what the features count
    wells = [ref.cumulative_wells(ref.to_lists(b)) for b in boards]
    assert max(wells) > 10 and max(ref.holes(ref.to_lists(b)) for b in boards) > 5


def test_placement_features_match_reference_on_random_boards(monkeypatch):
    rng = np.random.default_rng(21)
    eroded = []
    cases = [(board, int(rng.integers(7))) for board in random_boards()[:30]]
    cases += [(random_stack(rng), piece) for _ in range(40) for piece in range(7)]
    for k, (board, piece) in enumerate(cases):
        board[:4] = False  # room at the top for most actions
        lists = ref.to_lists(board)
        actions = np.array([a for a in range(40) if ref.feasible(lists, piece, a)])
        got = code_placement_features(monkeypatch, board, piece, actions)
        for n, a in enumerate(actions):
            want = ref.eltetris_placement_features(lists, piece, int(a))
            assert got["landing_height"][n] == want["landing_height"], (k, piece, a)
            assert got["eroded_cells"][n] == want["eroded_cells"], (k, piece, a)
            eroded.append(want["eroded_cells"])
    # single and multi-line clears with pieces partly outside the cleared rows occurred
    assert {1, 2, 3, 4, 6, 8, 9}.issubset(set(eroded)), sorted(set(eroded))
    assert sum(1 for e in eroded if e > 0) > 50


def test_eltetris_weights_are_el_tetris():
    from difftetris_cli.game.expert import ELTETRIS_WEIGHTS
    assert ELTETRIS_WEIGHTS == ref.ELTETRIS_WEIGHTS


@pytest.mark.parametrize("board,piece,next_piece", [
    (ref.random_play_board(1, 12), 2, 6), (ref.random_play_board(3, 40), 6, 1), (WELLS_BOARD, 0, 3),
    (tall_board(), 3, 0), (blocked_next_board(), 0, 3),
])
def test_eltetris_expert_scores_match_brute_force(board, piece, next_piece):
    """The whole El-Tetris two-piece search against the per-cell brute force."""
    want = ref.eltetris_expert_scores(ref.to_lists(board), piece, next_piece, 1.0e4)
    got = expert_scores(T.pack_rows(board[None]), piece, next_piece, "eltetris", 1.0e4).scores
    for a in range(40):
        if math.isinf(want[a]):
            assert got[a] == -np.inf, a
        else:
            assert got[a] == pytest.approx(want[a], abs=1e-8), (a, got[a], want[a])
