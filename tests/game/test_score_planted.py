"""``score.plan_values`` and ``score.expectimax_values`` against the slow per-cell reference
(``tests/reference.py`` and ``test_expert_tetris``'s plan values), on boards picked so that
each rule matters: a dead plan's whole death cost, a dead prefix among the best N, a third
piece with no feasible placement, and prefixes ranked outside the best N.

The reference plays every prefix one cell at a time and follows the docstring of
``expectimax_values``: the best ``top`` prefixes by two-placement value (ties: the order
given) that did not die are each continued by every feasible placement of each of the 7
pieces; each piece's best value (a piece with no feasible placement: the prefix's value
minus the death cost) is averaged over the 7; every other prefix ranks below all of those
expectations, in its two-placement order.
"""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest
import reference as ref

from difftetris_cli.game import engine as T
from difftetris_cli.game import expert as X
from difftetris_cli.game.score import expectimax_values, plan_values
from difftetris_cli.game.states import realistic_states

from .test_expert_tetris import ref_plan, ref_stack

I, J, L, O, S, Z, TT = range(7)  # noqa: E741 (the pieces, by their letters)
PENALTY = 100.0


def prefixes(board: list[list[bool]], piece: int, nxt: int) -> tuple[list[list[int]], list[bool]]:
    """Every two-placement prefix on the reference engine, as the samplers pad them: a
    first placement that tops out (or leaves no room for ``nxt``) is ``[a1, -1]``, dead."""
    out, dead = [], []
    for a1 in range(40):
        if not ref.feasible(board, piece, a1):
            continue
        b1, _, over = ref.place(board, piece, a1)
        seconds = [a2 for a2 in range(40) if ref.feasible(b1, nxt, a2)]
        if over or not seconds:
            out.append([a1, -1])
            dead.append(True)
            continue
        for a2 in seconds:
            out.append([a1, a2])
            dead.append(ref.place(b1, nxt, a2)[2])
    return out, dead


def moves_of(prefix: list[int], pieces: list[int]) -> list[tuple[int, int]]:
    return [(p, a) for p, a in zip(pieces, prefix, strict=True) if a >= 0]


def ref_two(board, prefix, pieces, dead, params, penalty) -> float:
    low = ref_stack(board, params.well_column) < params.high_stack
    return ref_plan(board, moves_of(prefix, pieces), params, low, params.death + penalty,
                    dead=dead)[0]


def ref_expectation(board, prefix, pieces, params, penalty) -> float:
    """The mean over the 7 third pieces of the best third placement after a live prefix."""
    low = ref_stack(board, params.well_column) < params.high_stack
    death = params.death + penalty
    moves = moves_of(prefix, pieces)
    two, b2, _ = ref_plan(board, moves, params, low, death)
    total = 0.0
    for p3 in range(7):
        thirds = [a for a in range(40) if ref.feasible(b2, p3, a)]
        if not thirds:
            total += two - death  # no placement of this piece: the game ends
        else:
            total += max(ref_plan(board, [*moves, (p3, a)], params, low, death)[0]
                         for a in thirds)
    return total / 7


def ref_kept(two: list[float], dead: list[bool], top: int) -> list[int]:
    order = sorted(range(len(two)), key=lambda i: -two[i])  # stable: ties keep their order
    return [i for i in order[:top] if not dead[i]]


def check_expectimax(board_array, piece, nxt, params, top, penalty=PENALTY):
    """``expectimax_values`` of every prefix on the board against the reference; returns
    ``(got, two, kept, rest, expectations)`` for the caller's own checks."""
    board = ref.to_lists(board_array)
    plans, dead = prefixes(board, piece, nxt)
    rows = T.pack_rows(board_array[None])
    got = expectimax_values(rows, np.array(plans), np.array([piece, nxt]), np.array(dead),
                            penalty, top, params)
    two = [ref_two(board, p, [piece, nxt], d, params, penalty)
           for p, d in zip(plans, dead, strict=True)]
    kept = ref_kept(two, dead, top)
    expect = {i: ref_expectation(board, plans[i], [piece, nxt], params, penalty) for i in kept}
    for i in kept:
        assert got[i] == pytest.approx(expect[i], rel=1e-12, abs=1e-9), plans[i]
    rest = [i for i in range(len(plans)) if i not in expect]
    if expect and rest:
        # below every expectation, in their two-placement order
        assert max(got[rest]) < min(expect.values())
        by_two = sorted(rest, key=lambda i: two[i])
        for a, b in zip(by_two[:-1], by_two[1:], strict=True):  # neighbours, by two
            if two[b] > two[a]:
                assert got[b] > got[a], (plans[a], plans[b])
            else:
                assert got[b] == got[a], (plans[a], plans[b])
    return got, np.array(two), kept, rest, expect, plans, np.array(dead)


# --------------------------------------------------------------------------- the death cost
def walled() -> np.ndarray:
    """Rows 1-19 filled in columns 0-8 (no line can clear: column 0 is empty below row 1),
    column 9 empty to the floor. Row 0 is free, row 1 is full but for the well: a flat
    piece locks in row 0 (a top-out), an upright I drops down column 9 and lives, and an
    O, S, Z or T has no feasible placement at all."""
    board = np.zeros((20, 10), dtype=bool)
    board[1:, :9] = True
    board[2:, 0] = False
    return board


@pytest.mark.parametrize("high_stack", [X.tetris_params().high_stack, T.ROWS + 1],
                         ids=["eltetris", "low-stack"])
@pytest.mark.parametrize("penalty", [0.0, PENALTY, 2500.0])
def test_a_dead_plan_pays_the_teachers_death_and_the_penalty(high_stack, penalty):
    """A plan that tops out loses ``params.death + death_penalty``: the value is the
    reference's terms of the plan minus both (for each penalty, so the penalty counts)."""
    params = replace(X.tetris_params(), high_stack=high_stack)
    board = ref.to_lists(walled())
    flat = [0, -1]  # the flat I locks in row 0
    assert ref.place(board, I, 0)[2]
    alive = [19, 19]  # two upright I's down the well
    got = plan_values(T.pack_rows(walled()[None]), np.array([flat, alive]), np.array([I, I]),
                      np.array([True, False]), penalty, params)
    low = ref_stack(board) < params.high_stack
    terms, _, _ = ref_plan(board, [(I, 0)], params, low, 0.0)
    assert got[0] == pytest.approx(terms - params.death - penalty, rel=1e-12)
    assert got[1] == pytest.approx(ref_two(board, alive, [I, I], False, params, penalty),
                                   rel=1e-12)


# --------------------------------------------------------------------------- expectimax
def test_dead_prefixes_are_not_continued_and_a_blocked_piece_costs_the_death():
    """On ``walled`` with I then I, 14 of the 15 prefixes die and all are among the best
    16: only the two upright I's are continued, and O, S, Z and T have no placement after
    them, so four sevenths of the expectation is the death. The dead prefixes rank below
    it in their two-placement order. The live prefix's value is also the teacher's own
    expectimax score of its first action (``expert.tetris_scores``)."""
    params = replace(X.tetris_params(), expectimax_plans=16)
    got, two, kept, rest, expect, plans, dead = check_expectimax(walled(), I, I, params, 16)
    assert len(plans) == 15 and dead.sum() == 14 and [plans[i] for i in kept] == [[19, 19]]
    assert len(rest) == 14
    # the blocked pieces, by the reference engine
    b2 = ref.to_lists(walled())
    for a in (19, 19):
        b2 = ref.place(b2, I, a)[0]
    blocked = [p for p in range(7) if not any(ref.valid_actions(b2, p))]
    assert blocked == [O, S, Z, TT]
    (live,) = kept
    death = params.death + PENALTY
    assert got[live] < two[live] - len(blocked) * death / 7 + 1e3  # the deaths are in it
    teacher = X.tetris_scores(T.pack_rows(walled()[None]), I, I, PENALTY, params)
    assert got[live] == pytest.approx(teacher[19], rel=1e-12)
    # a dead prefix is never worth more than the live one, whatever the top N
    assert max(got[dead]) < got[live]


def test_a_dead_prefix_inside_the_top_n_is_skipped_not_continued():
    """With no death cost, dead prefixes rank among the best by their terms alone; the
    ply must still skip them (the best N live ones are the ones continued)."""
    params = replace(X.tetris_params(), death=0.0)
    board = ref.to_lists(walled())
    plans, dead = prefixes(board, I, I)
    two = [ref_two(board, p, [I, I], d, params, 0.0) for p, d in zip(plans, dead, strict=True)]
    top = len(plans)
    got, *_ = check_expectimax(walled(), I, I, params, top, penalty=0.0)
    assert any(dead[i] for i in ref_kept(two, [False] * len(two), 3))  # a dead one is high
    live = [i for i, d in enumerate(dead) if not d]
    assert all(got[i] < min(got[live]) for i, d in enumerate(dead) if d)


STATES = [*realistic_states(6, seed=11)]


@pytest.mark.parametrize("i", range(len(STATES)))
@pytest.mark.parametrize("top", [1, 3])
def test_prefixes_outside_the_top_n_keep_their_two_placement_order(i, top):
    """Real mid-game boards, the best 1 or 3 continued: those match the reference's
    expectations, and every other prefix ranks below them, the better of two prefixes by
    two-placement value above the other."""
    rows, piece, nxt = STATES[i]
    board = T.unpack_rows(rows)[0]
    got, two, kept, rest, expect, plans, dead = check_expectimax(
        board, piece, nxt, X.tetris_params(), top)
    assert len(kept) >= 1 and len(rest) >= 3 and len(set(two[rest].tolist())) >= 3


def test_without_a_top_n_the_values_are_the_two_placement_ones():
    rows, piece, nxt = STATES[0]
    board = ref.to_lists(T.unpack_rows(rows)[0])
    plans, dead = prefixes(board, piece, nxt)
    got = expectimax_values(rows, np.array(plans), np.array([piece, nxt]), np.array(dead),
                            PENALTY, 0, X.tetris_params())
    want = [ref_two(board, p, [piece, nxt], d, X.tetris_params(), PENALTY)
            for p, d in zip(plans, dead, strict=True)]
    assert got.tolist() == pytest.approx(want, rel=1e-12)
    assert not any(math.isinf(v) for v in want)
