"""benchmarks/clairvoyant.py searches the plans of the true pieces:

* with every placement kept (``--top`` and ``--width`` large), the first action it plays is
  the first action of the best of all the plans of the known pieces, each valued by the
  evaluation of its placements (an exhaustive reference);
* depth 2 is the teacher's two-piece search without its ply, game for game;
* the games are the game's own: each episode's pieces are ``engine.episode_rng``'s.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from helpers import benchmark_script

from difftetris_cli.game import engine as T
from difftetris_cli.game import expert as X


@pytest.fixture(scope="module")
def cv():
    with benchmark_script("clairvoyant") as mod:
        yield mod


@pytest.fixture(scope="module")
def surface():
    yield X.parse_tetris_weights(Path(X.tetris_weights_file("surface")).read_text())


def boards(n: int = 4, seed: int = 3):
    """Low boards of uneven columns, the well open: nothing dies within four placements."""
    rng = np.random.default_rng(seed)
    out = np.zeros((n, T.ROWS), np.int32)
    for b in range(n):
        for c in range(9):
            h = int(rng.integers(0, 6))
            for r in range(T.ROWS - h, T.ROWS):
                out[b, r] |= 1 << c
        out[b, T.ROWS - 1] &= ~(1 << int(rng.integers(0, 9)))  # a hole under the stack
    return out


def exhaustive_first(params, rows, pieces):
    """The first action of the best plan among all the plans of ``pieces`` from ``rows``
    (one board), each valued by ``_Plans.values``; ties to the lower first action."""
    weights, low, surface = params.root_arrays(rows[None])
    death = np.array([params.death + T.DEFAULT_DEATH_PENALTY])
    plans = X._Plans.start(rows[None], np.array([pieces[0]]))
    for p in pieces[1:]:
        _, plans = plans.children(np.full(plans.root.size, p))
    assert not plans.over.any()
    v = plans.values(weights, low, params.well_column, death, surface)
    per_first = np.full(T.N_ACTIONS, -np.inf)
    np.maximum.at(per_first, plans.first, v)
    return int(np.argmax(per_first))


@pytest.mark.parametrize("pieces", [(3, 0, 3), (3, 6, 0, 3), (0, 3, 4, 3)])
def test_the_full_search_plays_the_best_plans_first_action(cv, surface, pieces):
    rows = boards()
    piece = np.full(len(rows), pieces[0])
    nxt = np.full(len(rows), pieces[1])
    future = np.tile(np.array(pieces[2:]), (len(rows), 1))
    got = cv.clairvoyant_actions(surface, rows, piece, nxt, future, top=10_000, width=100)
    want = [exhaustive_first(surface, r, pieces) for r in rows]
    assert got.tolist() == want


def test_boards_of_one_batch_each_search_their_own_pieces(cv, surface):
    # the pieces with the fewest placements (O, S, Z, I), so the reference stays small
    rng = np.random.default_rng(8)
    rows = boards(12, seed=5)
    pieces = rng.choice([0, 3, 4, 5], size=(12, 4))
    got = cv.clairvoyant_actions(surface, rows, pieces[:, 0], pieces[:, 1], pieces[:, 2:],
                                 top=10_000, width=100)
    want = [exhaustive_first(surface, r, p) for r, p in zip(rows, pieces, strict=True)]
    assert got.tolist() == want


def test_each_board_searches_its_own_future(cv, surface):
    rows = boards()
    rng = np.random.default_rng(0)
    piece, nxt = rng.integers(7, size=4), rng.integers(7, size=4)
    future = rng.integers(7, size=(4, 2))
    together = cv.clairvoyant_actions(surface, rows, piece, nxt, future, 16, 2)
    alone = [int(cv.clairvoyant_actions(surface, rows[i: i + 1], piece[i: i + 1],
                                        nxt[i: i + 1], future[i: i + 1], 16, 2)[0])
             for i in range(4)]
    assert together.tolist() == alone


def test_depth_two_is_the_two_piece_search(cv, surface):
    with benchmark_script("tune_teacher") as tt:
        ref = tt.play_lockstep([surface], [(0, 0), (0, 1), (0, 2)], 150, 0)
    got = cv.play(surface, 0, [0, 1, 2], 2, 150, 16, 2)
    assert got["score"].tolist() == ref["score"][0].tolist()
    assert got["lines"].tolist() == ref["lines"][0].tolist()


def test_the_pieces_are_the_games(cv):
    seq = cv.piece_sequences(4, [0, 3], 50)
    for j, e in enumerate([0, 3]):
        rng = T.episode_rng(4, e)
        assert seq[j].tolist() == [int(rng.integers(T.N_PIECES)) for _ in range(50)]


def test_a_plans_value_is_its_best_continuation_over_the_known_pieces(cv, surface):
    rows = boards(3, seed=9)
    future = np.array([[4, 3], [0, 5], [3, 3]])
    weights, low, sw = surface.root_arrays(rows)
    death = np.full(3, surface.death + T.DEFAULT_DEATH_PENALTY)
    args = (weights, low, surface.well_column, death, sw)
    plans = X._Plans.start(rows, np.array([3, 5, 0]))
    fallback = plans.values(*args)
    got = cv._known_ply(plans, future, 0, 100, fallback, args, death)
    # the reference: every continuation built, the best of each plan's
    idx, kids = plans.children(future[plans.root, 0])
    idx2, leaves = kids.children(future[kids.root, 1])
    assert not leaves.over.any()
    best = np.full(plans.root.size, -np.inf)
    np.maximum.at(best, idx[idx2], leaves.values(*args))
    assert np.array_equal(got, best)
    # the greedy search (one placement kept for the next piece) is worth less somewhere
    greedy = cv._known_ply(plans, future, 0, 1, fallback, args, death)
    assert (greedy <= got).all() and (greedy < got).any()


def test_the_sampled_player_takes_the_mean_over_its_futures(cv, surface):
    rows = boards(5, seed=2)
    rng = np.random.default_rng(4)
    piece, nxt = rng.integers(7, size=5), rng.integers(7, size=5)
    futures = rng.integers(7, size=(5, 3, 2))
    got = cv.sampled_values(surface, rows, piece, nxt, futures, 16, 2)
    each = np.stack([cv.first_action_values(surface, rows, piece, nxt, futures[:, m], 16, 2)
                     for m in range(3)], axis=1)
    assert np.array_equal(got, each.mean(axis=1))
    assert (cv.sampled_actions(surface, rows, piece, nxt, futures, 16, 2).tolist()
            == cv.best_first(each.mean(axis=1)).tolist())
    # told one future three times, it plays what the clairvoyant player plays
    same = np.repeat(futures[:, :1], 3, axis=1)
    assert (cv.sampled_actions(surface, rows, piece, nxt, same, 16, 2).tolist()
            == cv.clairvoyant_actions(surface, rows, piece, nxt, futures[:, 0], 16, 2).tolist())
