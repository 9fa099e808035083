"""``--tail teacher``: the rollout policy (the teacher's two-piece search without its ply,
among the model's top proposals) against the teacher's own one-board search."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch
from reference import random_play_board

from difftetris_cli.game import engine as T
from difftetris_cli.game.expert import tetris_params, tetris_scores, tetris_scores_among
from difftetris_cli.game.score import plan_values
from difftetris_cli.planning.base import PlanState
from difftetris_cli.planning.causal.model import PlanModelV2, PlanModelV2Config
from difftetris_cli.planning.causal.planner import PlannerV2
from difftetris_cli.planning.causal.spec import TEACHER_TAIL_TOP

TWO_PIECE = dataclasses.replace(tetris_params(), expectimax_plans=0)


def _boards(n: int) -> np.ndarray:
    """Boards of random play, low and high stacks (both of the teacher's modes)."""
    return T.pack_rows(np.stack([random_play_board(s, 4 + 5 * s) for s in range(n)])).astype(
        np.int32)


def test_scores_among_are_the_teachers_two_piece_scores_of_those_actions():
    rows = _boards(8)
    rng = np.random.default_rng(3)
    pieces, nxt = rng.integers(7, size=8), rng.integers(7, size=8)
    props = rng.integers(-1, 40, size=(8, 6))  # -1 and infeasible ids included
    got = tetris_scores_among(rows, pieces, nxt, props, params=TWO_PIECE, death_penalty=50.0)
    for i in range(8):
        ref = tetris_scores(rows[i:i + 1], int(pieces[i]), int(nxt[i]), 50.0, params=TWO_PIECE)
        want = np.where(props[i] >= 0, ref[np.maximum(props[i], 0)], -np.inf)
        np.testing.assert_array_equal(got[i], want)
    assert np.isfinite(got).any() and np.isinf(got).any()


def test_scores_among_with_the_next_piece_unknown_value_the_one_placement_plan():
    rows = _boards(6)
    rng = np.random.default_rng(4)
    pieces = rng.integers(7, size=6)
    props = np.tile(np.arange(40), (6, 1))
    got = tetris_scores_among(rows, pieces, np.full(6, -1), props, params=TWO_PIECE)
    for i in range(6):
        feas = np.flatnonzero(T.valid_mask_rows(rows[i:i + 1], pieces[i:i + 1])[0])
        over = np.array([T.place_rows(rows[i:i + 1], pieces[i:i + 1], np.array([a]))[2][0]
                         for a in feas])
        ref = plan_values(rows[i:i + 1], feas[:, None], np.array([pieces[i]]), over, 0.0,
                          params=TWO_PIECE)
        np.testing.assert_array_equal(got[i, feas], ref)
        assert np.isinf(np.delete(got[i], feas)).all()


def _tiny_v2(horizon: int = 4) -> PlanModelV2:
    torch.manual_seed(0)
    return PlanModelV2(PlanModelV2Config(horizon=horizon, d_model=32, n_layers=1, n_heads=2,
                                         d_ff=32)).eval()


def test_teacher_tail_plays_the_teachers_choice_among_the_models_top_proposals():
    planner = PlannerV2(_tiny_v2(), K=4, H=4, rerank="score", tail="teacher")
    rng = np.random.default_rng(0)
    rows = _boards(7)
    pieces = rng.integers(7, size=(7, 3))
    feas = T.valid_mask_rows(rows, pieces[:, 0])
    logits = rng.normal(size=(7, 40)).astype(np.float32)
    greedy = np.where(feas, logits, -np.inf).argmax(axis=1)
    got = planner._teacher_tail(rows, pieces, feas, logits, greedy)
    changed = 0
    for i in range(7):
        ids = sorted((a for a in range(40) if feas[i, a]), key=lambda a: (-logits[i, a], a))
        ids = ids[:TEACHER_TAIL_TOP]
        ref = tetris_scores(rows[i:i + 1], int(pieces[i, 0]), int(pieces[i, 1]),
                            planner.death_penalty, params=TWO_PIECE)
        best = max(ids, key=lambda a: (ref[a], -ids.index(a)))  # ties: the more likely
        assert got[i] == best
        changed += int(best != greedy[i])
    assert changed  # the rollout policy is not the model's greedy guess


def test_teacher_tail_rolls_every_future_out_with_the_teacher():
    """The sampler's tails under --tail teacher are the teacher's choices, step by step."""
    planner = PlannerV2(_tiny_v2(), K=3, H=4, rerank="score", tail="teacher", futures=2)
    calls = []
    orig = planner._teacher_tail

    def spy(rows, pieces, feas, logits, greedy):
        out = orig(rows, pieces, feas, logits, greedy)
        calls.append((rows.copy(), pieces.copy(), out.copy()))
        return out

    planner._teacher_tail = spy
    planner.start_episode(0, 0)
    state = PlanState(rows=np.zeros((1, T.ROWS), np.int32), piece=2, next_piece=5)
    planner.plan(state)
    assert len(calls) == 2  # H - 2 tail steps, each one batched call over the live rows
    assert calls[0][0].shape[0] == 3 * 2  # K prefixes x M futures


def test_teacher_tail_goes_with_rerank_value_or_score():
    with pytest.raises(Exception, match="teacher goes with --rerank value or score"):
        PlannerV2(_tiny_v2(), K=4, H=4, rerank="heuristic", tail="teacher")


def test_teacher_tail_under_score_values_the_prefix_with_the_teachers_ply():
    """At H=2 there is no tail: --tail teacher is --tail expectimax, score for score; at H=4
    the prefix keeps the ply and only the tail's deaths (now the teacher's) are charged."""
    state = PlanState(rows=_boards(4)[3:4], piece=1, next_piece=6)
    runs = {}
    for tail in ("teacher", "expectimax"):
        planner = PlannerV2(_tiny_v2(), K=6, H=2, rerank="score", tail=tail)
        planner.start_episode(3, 0)
        runs[tail] = planner.plan(state).rollout_scores
    np.testing.assert_array_equal(runs["teacher"], runs["expectimax"])
    planner = PlannerV2(_tiny_v2(), K=6, H=2, rerank="score", tail="survival")
    planner.start_episode(3, 0)
    assert not np.array_equal(planner.plan(state).rollout_scores, runs["teacher"])
