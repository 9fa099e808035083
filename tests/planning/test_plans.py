"""Every planner's ``Decision.plan``: the chosen plan it expected, whose first action it plays.

The plan holds one piece per action: the real current and next piece, then the imagined
ones; -1 after the imagined game's end. Episodes are played with the real episode loop
(``play_episode``), so the plan is checked against the row the registry gets.
"""

from __future__ import annotations

import json

import numpy as np
import pytest

from difftetris_cli.evaluation.config import EvalConfig, build_planner
from difftetris_cli.evaluation.episode import play_episode
from difftetris_cli.game import engine as T
from difftetris_cli.game.expert import eltetris_board_terms, expert_scores, placement_terms
from difftetris_cli.planning.base import Plan, expert_plan, replayed_plan

STEPS = 20

CONFIGS = {
    "maskgit": {"denoiser": "v1", "K": 8, "H": 4},
    "maskgit-none": {"denoiser": "v1", "K": 8, "H": 3, "constraint": "none"},
    "causal": {"denoiser": "v2", "K": 8, "H": 4},
    "causal-futures": {"denoiser": "v2", "K": 8, "H": 5, "futures": 3, "tail": "leaf"},
    "causal-h1": {"denoiser": "v2", "K": 4, "H": 1},
    "expert": {"planner": "expert", "expert_eval": "heuristic"},
    "expert-tetris": {"planner": "expert", "expert_eval": "tetris"},
    "dqn": {"planner": "dqn"},
}


def episode(name: str):
    cfg = EvalConfig(**(CONFIGS[name] | {"episodes": 1, "max_steps": STEPS, "seed": 4}))
    cfg.validate()
    return cfg, play_episode(build_planner(cfg), cfg, 0)[1]


@pytest.mark.parametrize("name", list(CONFIGS))
def test_every_planner_records_the_plan_it_played_first(name):
    cfg, rows = episode(name)
    length = {"expert": 2, "dqn": 1}.get(cfg.planner, cfg.H)
    for i, row in enumerate(rows):
        plan = Plan.from_json(row["plan"])
        assert plan is not None and row["plan"] == plan.to_json()
        assert plan.actions[0] == row["action"]  # what it played first
        assert len(plan.actions) == len(plan.pieces) == length
        assert plan.pieces[:2] == (row["piece"], row["next_piece"])[:length]
        assert all(0 <= p < T.N_PIECES for p in plan.pieces)
        if i + 1 < len(rows) and length > 1:  # n is the piece the game deals next
            assert plan.pieces[1] == rows[i + 1]["piece"]
        # -1 only as a tail: once the imagined game ended, nothing more is planned
        ended = [a < 0 for a in plan.actions]
        assert ended == sorted(ended)


@pytest.mark.parametrize("name", ["maskgit", "causal", "expert-tetris"])
def test_plans_are_replayable_and_end_with_the_imagined_game(name):
    _, rows = episode(name)
    for row in rows:
        plan = Plan.from_json(row["plan"])
        board = T.unpack_board_bytes(row["board"])
        for piece, action in zip(plan.pieces, plan.actions, strict=True):
            if action < 0:
                break
            sim = T.placement(board, piece, action)
            assert sim["feasible"]  # masked sampling: every planned action is legal
            board = sim["after"]


@pytest.mark.parametrize("evaluation", ["heuristic", "eltetris"])
def test_the_expert_plan_is_the_two_piece_plan_its_search_valued(evaluation):
    """The plan's value, computed here by hand, is the score the search gave its first action."""
    game = T.TetrisGame(2, 0, 40)
    while not game.done:
        rows = game.rows.copy()
        choice = expert_scores(rows, game.piece, game.next_piece, evaluation, 100.0)
        plan = expert_plan(rows, game.piece, game.next_piece, choice.action, evaluation, 100.0)
        assert plan.actions[0] == choice.action
        assert plan.pieces == (game.piece, game.next_piece)
        if plan.actions[1] >= 0:
            r1, l1, _, t1 = placement_terms(rows, np.array([game.piece]),
                                            np.array([plan.actions[0]]))
            r2, l2, over2, t2 = placement_terms(r1, np.array([game.next_piece]),
                                                np.array([plan.actions[1]]))
            if evaluation == "eltetris":
                value = t1[0] + t2[0] + eltetris_board_terms(r2)[0] - 100.0 * over2[0]
            else:
                value = T.heuristic_score_rows(r2, l1 + l2, over2, 100.0)[0]
            assert value == pytest.approx(choice.scores[choice.action], abs=1e-9)
        game.step(choice.action)


def test_plan_json_is_compact_and_strict():
    plan = Plan((12, 5, -1), (3, 1, 6))
    assert plan.to_json() == '{"actions":[12,5,-1],"pieces":[3,1,6]}'
    assert Plan.from_json(plan.to_json()) == plan
    assert json.loads(plan.to_json()) == {"actions": [12, 5, -1], "pieces": [3, 1, 6]}
    for bad in (None, "", "not json", "[1,2]", '{"actions":[1]}', '{"actions":[1],"pieces":[]}'):
        assert Plan.from_json(bad) is None
    with pytest.raises(ValueError):
        Plan((), ())


def test_replayed_plan_marks_the_steps_after_an_imagined_death():
    board = np.zeros((20, 10), dtype=bool)
    board[2:, :9] = True  # two free rows on top: an O there fills row 0 (a top-out)
    rows = T.pack_rows(board[None])
    o = T.PIECE_NAMES.index("O")
    plan = replayed_plan(rows, np.array([0, 0, 0]), np.array([o, o, o, o]))
    assert plan.actions[0] == 0 and plan.actions[1:] == (-1, -1)
    assert plan.pieces == (o, o, o)
