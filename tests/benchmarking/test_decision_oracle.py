"""benchmarks/decision_oracle.py values a recorded placement against its alternative by
playing both on over common futures:

* the batched play-on is each game played alone by the teacher's own scores, game ends
  included;
* both branches of a decision see the same pieces: an alternative equal to the recorded
  placement is worth exactly as much, future by future;
* a branch's value starts with its placement's own points, and a game that ends scores
  nothing after;
* the classes pick the decisions the docstring names, and the alternatives keep out of the
  well (or, for ``build``, go into it).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from helpers import benchmark_script

from difftetris_cli.game import engine as T
from difftetris_cli.game import expert as X

WELL_I = 1 * 10 + 9  # the vertical I in the well column


@pytest.fixture(scope="module")
def oracle():
    with benchmark_script("decision_oracle") as mod:
        yield mod


@pytest.fixture(scope="module")
def surface():
    yield X.parse_tetris_weights(Path(X.tetris_weights_file("surface")).read_text())


def ready_board(rows_ready: int, junk_rows: int = 0) -> np.ndarray:
    """The nine columns outside the well full for ``rows_ready`` rows (the well empty),
    under ``junk_rows`` rows with one gap each outside the well (column 0) and the well
    filled."""
    b = np.zeros(T.ROWS, np.int32)
    full = (1 << 9) - 1
    for r in range(rows_ready):
        b[T.ROWS - 1 - junk_rows - r] = full
    for r in range(junk_rows):
        b[T.ROWS - 1 - r] = T.FULL_ROW & ~1
    return b


def buried(rows: int) -> np.ndarray:
    """``rows`` rows from the floor, each full but for one cell, the gaps staggered so
    that every gap below the top row is covered: a board that cannot be dug out."""
    b = np.zeros(T.ROWS, np.int32)
    for r in range(T.ROWS - rows, T.ROWS):
        b[r] = T.FULL_ROW & ~(1 << (3 * r % T.COLS))
    return b


def decisions(boards, piece, nxt, action):
    b = np.stack(boards).astype(np.int32)
    piece, action = np.asarray(piece, np.int64), np.asarray(action, np.int64)
    lines = T.place_rows(b, piece, action)[1].astype(np.int64)
    return {"boards": b, "piece": piece, "next_piece": np.asarray(nxt, np.int64),
            "action": action, "lines": lines}


def test_play_on_is_each_game_played_alone(oracle, surface):
    rng = np.random.default_rng(5)
    boards = np.stack([ready_board(2), ready_board(6, 2), ready_board(11, 4),
                       np.zeros(T.ROWS, np.int32), ready_board(14, 3), buried(18), buried(18),
                       buried(19)])
    piece = rng.integers(T.N_PIECES, size=len(boards))
    seqs = rng.integers(T.N_PIECES, size=(len(boards), 40))
    points, alive, rows = oracle.play_on(surface, boards, piece, seqs, expectimax=0)
    assert not alive.all() and alive.any()  # buried games end, the others go on
    for g in range(len(boards)):
        b, cur, pts, on = boards[g: g + 1].copy(), int(piece[g]), 0, True
        for k in range(seqs.shape[1]):
            nxt = int(seqs[g, k])
            sc = oracle.teacher_scores(surface, b, np.array([cur]), np.array([nxt]), 0)[0]
            st = T.play_step(b, np.array([cur]), np.array([int(np.argmax(sc))]),
                             np.array([nxt]))
            if st.feasible[0]:
                b = st.rows[:1]
            pts += int(st.points[0])
            if not st.feasible[0] or st.game_over[0]:
                on = False
                break
            cur = nxt
        assert (points[g], alive[g]) == (pts, on), g
        assert np.array_equal(rows[g], b[0]), g


def test_an_alternative_equal_to_the_record_is_worth_the_same_in_every_future(oracle,
                                                                              surface):
    boards = [ready_board(3), ready_board(5, 1), ready_board(9, 2)]
    d = decisions(boards, [0, 3, 6], [4, 0, 2], [WELL_I, 4, 3])
    idx = np.arange(3)
    v = oracle.branch_values(surface, d, idx, d["action"].copy(), 6, 30, 0, seed=11)
    assert np.array_equal(v["points"][:, 0], v["points"][:, 1])
    # and the futures differ between themselves, so the check above is not trivial
    assert len({tuple(f) for f in oracle.futures(idx, 6, 30, 11)[0]}) > 1


def test_futures_are_each_decisions_own(oracle):
    both = oracle.futures(np.array([3, 8]), 4, 20, seed=1)
    alone = oracle.futures(np.array([8]), 4, 20, seed=1)
    assert np.array_equal(both[1], alone[0])
    assert not np.array_equal(both[0], both[1])


def test_a_branch_counts_its_own_placement_and_nothing_after_its_game_ends(oracle, surface):
    # three rows ready: the I in the well is a triple (15 points); the alternative builds
    d = decisions([ready_board(3)], [0], [3], [WELL_I])
    alt = oracle.alternative(surface, d["boards"][0], 0, 3, "triple", 13, 0)
    assert alt is not None and not oracle.touches_well(np.array([0]), np.array([alt]))[0]
    v = oracle.branch_values(surface, d, np.array([0]), np.array([alt]), 2, 0, 0, seed=0)
    assert v["points"][0, 0].tolist() == [15, 15] and v["points"][0, 1].tolist() == [0, 0]
    # a board one placement from the top: the game ends at once and scores nothing more
    top = np.zeros(T.ROWS, np.int32)
    top[2:] = T.FULL_ROW & ~(1 << 9) & ~1
    d = decisions([top], [3], [3], [0])
    v = oracle.branch_values(surface, d, np.array([0]), np.array([0]), 2, 10, 0, seed=0)
    assert (v["points"] == 0).all() and not v["alive"].any()


def test_the_classes(oracle, surface):
    boards = [ready_board(3), ready_board(3), ready_board(2), ready_board(5), ready_board(14)]
    # 0: I in the well, a triple; 1: I flat on the stack; 2: an O in the well (junk);
    # 3: I in the well with 5 rows ready, a tetris (no class); 4: a triple on a 14-row stack
    d = decisions(boards, [0, 0, 3, 0, 0], [1, 1, 1, 1, 1], [WELL_I, 0, 8, WELL_I, WELL_I])
    assert oracle.select(d, "triple", 13).tolist() == [0]
    assert oracle.select(d, "build", 13).tolist() == [1]
    assert oracle.select(d, "junk", 13).tolist() == [2]
    # on a stack with a step (columns 2-8 a row taller) some S placements leave a hole
    flat = ready_board(2)
    flat[T.ROWS - 3] = ((1 << 9) - 1) & ~0b11
    s_actions = np.flatnonzero(T.valid_mask_rows(flat[None], np.array([4]))[0])
    after = T.place_rows(np.repeat(flat[None], s_actions.size, 0),
                         np.full(s_actions.size, 4), s_actions)[0]
    made = X.tetris_board_features(after, 9)[:, 2] > 0
    out = ~oracle.touches_well(np.full(s_actions.size, 4), s_actions)
    bad, good = s_actions[made & out], s_actions[~made & out]
    d = decisions([flat, flat], [4, 4], [1, 1], [int(bad[0]), int(good[0])])
    assert oracle.select(d, "hole", 13).tolist() == [0]
    # the alternative to a hole is hole-free and out of the well; build's goes into the well
    alt = oracle.alternative(surface, flat, 4, 1, "hole", 13, 0)
    res = T.place_rows(flat[None], np.array([4]), np.array([alt]))[0]
    assert X.tetris_board_features(res, 9)[0, 2] == 0
    assert not oracle.touches_well(np.array([4]), np.array([alt]))[0]
    alt = oracle.alternative(surface, flat, 0, 1, "build", 13, 0)
    assert oracle.touches_well(np.array([0]), np.array([alt]))[0]
    with pytest.raises(ValueError, match="unknown class"):
        oracle.select(d, "tetris", 13)
