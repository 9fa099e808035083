"""The two-piece expert (DESIGN §3) against a brute-force search over the reference engine."""

from __future__ import annotations

import math

import numpy as np
import pytest
import reference as ref

from difftetris_cli.game import engine as T
from difftetris_cli.game.expert import expert_scores


def midgame_board(seed: int, placements: int) -> np.ndarray:
    """A board reached by random feasible play (holes, overhangs, uneven stacks)."""
    rng = np.random.default_rng(seed)
    board = [[False] * 10 for _ in range(20)]
    for _ in range(placements):
        p = int(rng.integers(7))
        ok = [a for a, f in enumerate(ref.valid_actions(board, p)) if f]
        if not ok:
            break
        after, _, over = ref.place(board, p, int(rng.choice(ok)))
        if over:
            break
        board = after
    return ref.to_array(board)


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
    (midgame_board(1, 12), 2, 6, 100.0),
    (midgame_board(2, 25), 0, 3, 100.0),
    (midgame_board(3, 40), 6, 1, 100.0),
    (midgame_board(4, 8), 4, 5, 7.0),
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
