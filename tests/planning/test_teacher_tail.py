"""``--tail teacher``: the rollout policy (the teacher's two-piece search without its ply)
against the teacher's own one-board search, the rollout against a one-board loop on the
per-cell rules, and the planner's rollout rerank against its definition."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch
from reference import place, random_play_board, to_lists, valid_actions

from difftetris_cli.game import engine as T
from difftetris_cli.game import seeds
from difftetris_cli.game.expert import tetris_params, tetris_scores, tetris_scores_among
from difftetris_cli.game.rollout import ROLLOUT_POLICY_TOP, teacher_policy, teacher_rollout
from difftetris_cli.game.score import expectimax_values, plan_values
from difftetris_cli.planning.base import PlanState
from difftetris_cli.planning.causal.model import PlanModelV2, PlanModelV2Config
from difftetris_cli.planning.causal.planner import PlannerV2
from difftetris_cli.planning.causal.sampler import sample_plans_v2
from difftetris_cli.planning.causal.spec import ROLLOUT_TOP, SEARCH_WIDTH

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


def _policy_ref(rows: np.ndarray, piece: int, nxt: int) -> int:
    """The rollout policy on one board: the best 4 first placements by the one-placement
    value, then the best of them by the teacher's two-piece score; -1 if none."""
    feas = np.flatnonzero(T.valid_mask_rows(rows, np.array([piece]))[0])
    if feas.size == 0:
        return -1
    over = np.array([T.place_rows(rows, np.array([piece]), np.array([a]))[2][0] for a in feas])
    one = plan_values(rows, feas[:, None], np.array([piece]), over, 0.0, params=TWO_PIECE)
    cands = [int(feas[i]) for i in sorted(range(feas.size), key=lambda i: (-one[i], feas[i]))]
    cands = cands[:ROLLOUT_POLICY_TOP]
    two = tetris_scores(rows, piece, nxt, 0.0, params=TWO_PIECE)
    return max(cands, key=lambda a: (two[a], -cands.index(a)))


def test_the_rollout_policy_is_the_teachers_two_piece_choice_among_its_best_four():
    rows = _boards(9)
    rng = np.random.default_rng(5)
    pieces, nxt = rng.integers(7, size=9), rng.integers(7, size=9)
    got = teacher_policy(rows, pieces, nxt)
    want = [_policy_ref(rows[i:i + 1], int(pieces[i]), int(nxt[i])) for i in range(9)]
    assert got.tolist() == want
    full = rows.copy()
    full[:, :] = T.FULL_ROW ^ 1  # no piece fits anywhere
    assert (teacher_policy(full[:2], pieces[:2], nxt[:2]) == -1).all()


def test_a_rollout_matches_a_one_board_loop_on_the_per_cell_rules():
    rows = _boards(8)
    rng = np.random.default_rng(6)
    pieces = rng.integers(7, size=(8, 7))  # 6 placements, then the piece after them
    ro = teacher_rollout(rows, pieces)
    for b in range(8):
        board, points, dead, acts = to_lists(T.unpack_rows(rows[b:b + 1])[0]), 0, False, []
        for j in range(6):
            r = T.pack_rows(np.array(board, bool)[None]).astype(np.int32)
            a = _policy_ref(r, int(pieces[b, j]), int(pieces[b, j + 1]))
            if a < 0:
                dead = True
                break
            board, lines, over = place(board, int(pieces[b, j]), a)
            acts.append(a)
            points += {0: 0, 1: 2, 2: 5, 3: 15, 4: 60}[lines]
            if over:
                dead = True
                break
        if not dead:
            dead = not any(valid_actions(board, int(pieces[b, 6])))
        assert ro.points[b] == points and bool(ro.dead[b]) == dead
        assert ro.actions[b].tolist() == acts + [-1] * (6 - len(acts))
        np.testing.assert_array_equal(T.unpack_rows(ro.rows[b:b + 1])[0], np.array(board, bool))
    assert ro.dead.any() and (~ro.dead).any() and ro.points.any()


def test_a_rollout_dies_when_the_piece_after_it_has_no_place():
    rows = _boards(2)
    blocked = rows.copy()
    blocked[1, :] = T.FULL_ROW ^ 1  # only column 0 is empty: no O piece fits
    for length in (0, 1):
        pieces = np.full((2, length + 1), 3)  # O pieces (id 3)
        ro = teacher_rollout(np.stack([rows[0], blocked[1]]), pieces)
        assert ro.dead.tolist() == [False, True]


def _tiny_v2(horizon: int = 4) -> PlanModelV2:
    torch.manual_seed(0)
    return PlanModelV2(PlanModelV2Config(horizon=horizon, d_model=32, n_layers=1, n_heads=2,
                                         d_ff=32)).eval()


def test_teacher_tail_at_h2_is_the_expectimax_tail():
    state = PlanState(rows=_boards(4)[3:4], piece=1, next_piece=6)
    runs = {}
    for tail in ("teacher", "expectimax", "survival"):
        planner = PlannerV2(_tiny_v2(), K=6, H=2, rerank="score", tail=tail)
        planner.start_episode(3, 0)
        runs[tail] = planner.plan(state).rollout_scores
    np.testing.assert_array_equal(runs["teacher"], runs["expectimax"])
    assert not np.array_equal(runs["survival"], runs["teacher"])


def test_the_rollout_rerank_charges_each_prefix_its_rollouts_deaths():
    """Each of the best ROLLOUT_TOP alive prefixes by the ply is rolled out under the M
    futures; its value is the ply value minus the death cost x its dying share; the others
    pay the worst share. Checked on a tall board where some rollouts die."""
    board = random_play_board(11, 60)
    rows = T.pack_rows(board[None]).astype(np.int32)
    state = PlanState(rows=rows, piece=3, next_piece=0)
    K, H, M = 12, 6, 3  # H above the model's horizon (4): the rollout plays past it
    planner = PlannerV2(_tiny_v2(4), K=K, H=H, rerank="score", tail="teacher", futures=M)
    planner.start_episode(1, 2)
    dec = planner.plan(state)
    # the reference: the same prefixes and futures, drawn again from the same generator
    ref = PlannerV2(_tiny_v2(4), K=K, H=2, rerank="score", tail="expectimax", futures=M)
    ref.start_episode(1, 2)
    ref.H = H  # the futures of an H-step plan, then the H=2 sampler's prefixes
    futures = ref._futures(state)
    plans = sample_plans_v2(ref.model, rows, 3, 0, K, 2, 1.0, ref.rng, futures)
    base = expectimax_values(rows, plans.actions, np.array([3, 0]), plans.prefix_dead,
                             planner.death_penalty, tetris_params().expectimax_plans)
    alive = plans.usable & ~plans.prefix_dead
    order = [k for k in np.argsort(-np.where(alive, base, -np.inf), kind="stable")
             if alive[k]][:ROLLOUT_TOP]
    share = {}
    for k in order:
        deaths = [teacher_rollout(plans.prefix_rows[k:k + 1], futures[m:m + 1, : H - 1]).dead[0]
                  for m in range(M)]
        share[k] = float(np.mean(deaths))
    worst = max(share.values())
    cost = tetris_params().death + planner.death_penalty
    want = np.array([base[k] - cost * share.get(k, worst) if plans.usable[k] else -np.inf
                     for k in range(K)], dtype=np.float32)
    np.testing.assert_array_equal(dec.rollout_scores, want)
    assert 0 < worst  # the board is tall enough that some rollout dies
    assert dec.chosen == int(np.argmax(want))
    assert len(dec.plan.actions) == H
    if dec.chosen in share:  # its recorded plan: the prefix, then its rollout under future 0
        ro = teacher_rollout(plans.prefix_rows[dec.chosen:dec.chosen + 1], futures[:1, : H - 1])
        assert list(dec.plan.actions[2:]) == ro.actions[0].tolist()[: H - 2]
        assert list(dec.plan.pieces[2:]) == futures[0, : H - 2].tolist()


def test_teacher_tail_goes_with_rerank_score_only():
    for rerank in ("heuristic", "eltetris"):
        with pytest.raises(Exception, match="teacher goes with --rerank score"):
            PlannerV2(_tiny_v2(), K=4, H=4, rerank=rerank, tail="teacher")


def test_search_past_the_exact_horizon_charges_h4s_values_their_futures_deaths():
    """``--tail search`` at H = 8: the planner samples H = 4's prefixes (its survival
    futures come from their own generator) and values them as ``expectimax_values`` at
    depth 2 with those futures; on a tall board some imagined games end, so some values
    fall below H = 4's and none rises."""
    tall = np.array([[0, 0, 0, 479, 495, 447, 447, 495, 383, 479, 479, 495, 479, 479, 255,
                      507, 503, 495, 503, 447]], dtype=np.int32)
    state = PlanState(rows=tall, piece=5, next_piece=1)
    scores = {}
    for H in (4, 8):
        planner = PlannerV2(_tiny_v2(4), K=12, H=H, rerank="score", tail="search", futures=3)
        planner.start_episode(2, 1)
        scores[H] = planner.plan(state).rollout_scores
    # the reference: H = 4's prefixes drawn again, and the futures of the salted stream
    ref = PlannerV2(_tiny_v2(4), K=12, H=4, rerank="score", tail="search", futures=3)
    ref.start_episode(2, 1)
    plans = sample_plans_v2(ref.model, tall, 5, 1, 12, 2, 1.0, ref.rng, ref._futures(state))
    futures = np.random.default_rng([2, 1, seeds.SEARCH_FUTURES]).integers(T.N_PIECES,
                                                                          size=(3, 4))
    want = expectimax_values(tall, plans.actions, np.array([5, 1]), plans.prefix_dead,
                             ref.death_penalty, tetris_params().expectimax_plans, depth=2,
                             width=SEARCH_WIDTH, sampled=futures)
    np.testing.assert_array_equal(scores[8],
                                  np.where(plans.usable, want, -np.inf).astype(np.float32))
    h4, h8 = scores[4], scores[8]
    finite = np.isfinite(h4)
    assert (np.isfinite(h8) == finite).all()
    assert (h8[finite] <= h4[finite]).all() and (h8[finite] < h4[finite]).any()
