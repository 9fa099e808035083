"""The batched engine (difftetris_cli.game.engine) against the per-cell reference of DESIGN §1-2."""

from __future__ import annotations

import numpy as np
import pytest
import reference as ref
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from difftetris_cli.game import engine as T

SETTINGS = settings(max_examples=60, deadline=None,
                    suppress_health_check=[HealthCheck.too_slow])


# --------------------------------------------------------------------------- board strategy
@st.composite
def boards(draw) -> np.ndarray:
    """Random (20, 10) boards: any fill density, overhangs, filled top rows, full rows.

    ``top`` empties every row above it (``top = 0`` can fill row 0), ``density``
    is the fill probability below it, ``skyline`` turns the fill into columns of
    random height (optionally with holes punched in), and ``n_full`` rows are
    forced full.
    """
    seed = draw(st.integers(0, 2**32 - 1))
    rng = np.random.default_rng(seed)
    top = draw(st.integers(0, 20))
    density = draw(st.sampled_from([0.0, 0.1, 0.3, 0.5, 0.7, 0.9, 1.0]))
    style = draw(st.sampled_from(["random", "skyline", "skyline_holes"]))
    board = np.zeros((20, 10), dtype=bool)
    if style == "random":
        board[top:] = rng.random((20 - top, 10)) < density
    else:
        heights = rng.integers(0, 20 - top + 1, size=10)
        for c in range(10):
            if heights[c]:
                board[20 - heights[c]:, c] = True
        if style == "skyline_holes":
            board &= ~(rng.random((20, 10)) < density * 0.5)
    n_full = draw(st.integers(0, 3))
    if n_full and top < 20:
        for r in rng.choice(np.arange(top, 20), size=min(n_full, 20 - top), replace=False):
            board[r] = True
    return board


pieces = st.integers(0, 6)


def engine_vs_reference_valid(board: np.ndarray, piece: int) -> None:
    got = T.valid_mask(board[None], np.array([piece]))
    assert got.shape == (1, 40) and got.dtype == bool
    assert got[0].tolist() == ref.valid_actions(ref.to_lists(board), piece)


# --------------------------------------------------------------------------- property tests
@SETTINGS
@given(board=boards(), piece=pieces)
def test_valid_mask_matches_reference_b1(board, piece):
    engine_vs_reference_valid(board, piece)


@SETTINGS
@given(data=st.data())
def test_valid_mask_matches_reference_b64(data):
    bs = [data.draw(boards()) for _ in range(64)]
    ps = data.draw(st.lists(pieces, min_size=64, max_size=64))
    got = T.valid_mask(np.stack(bs), np.array(ps))
    assert got.shape == (64, 40)
    for b, p, row in zip(bs, ps, got, strict=True):
        assert row.tolist() == ref.valid_actions(ref.to_lists(b), p)


def check_place(bs: list[np.ndarray], ps: list[int], acts: list[int]) -> None:
    out, lines, over = T.place(np.stack(bs), np.array(ps), np.array(acts))
    assert out.shape == (len(bs), 20, 10) and out.dtype == bool
    assert lines.shape == over.shape == (len(bs),)
    for k, (b, p, a) in enumerate(zip(bs, ps, acts, strict=True)):
        rb, rl, ro = ref.place(ref.to_lists(b), p, a)
        np.testing.assert_array_equal(out[k], ref.to_array(rb), err_msg=f"piece {p} action {a}")
        assert int(lines[k]) == rl
        assert bool(over[k]) == ro


@SETTINGS
@given(board=boards(), piece=pieces)
def test_place_every_feasible_action_matches_reference(board, piece):
    acts = [a for a, ok in enumerate(ref.valid_actions(ref.to_lists(board), piece)) if ok]
    if not acts:
        return
    check_place([board] * len(acts), [piece] * len(acts), acts)
    for a in acts[:3]:  # and one at a time (B = 1)
        check_place([board], [piece], [a])


@SETTINGS
@given(data=st.data())
def test_place_matches_reference_b64(data):
    bs, ps, acts = [], [], []
    while len(bs) < 64:
        b, p = data.draw(boards()), data.draw(pieces)
        ok = [a for a, f in enumerate(ref.valid_actions(ref.to_lists(b), p)) if f]
        if ok:
            bs.append(b)
            ps.append(p)
            acts.append(data.draw(st.sampled_from(ok)))
    check_place(bs, ps, acts)


@SETTINGS
@given(data=st.data())
def test_place_sequence_matches_reference(data):
    """Play random feasible actions from the empty board until game over (realistic boards)."""
    seed = data.draw(st.integers(0, 2**32 - 1))
    rng = np.random.default_rng(seed)
    board = np.zeros((20, 10), dtype=bool)
    for _ in range(60):
        p = int(rng.integers(7))
        ok = [a for a, f in enumerate(ref.valid_actions(ref.to_lists(board), p)) if f]
        if not ok:
            break
        a = int(rng.choice(ok))
        check_place([board], [p], [a])
        rb, _, over = ref.place(ref.to_lists(board), p, a)
        board = ref.to_array(rb)
        if over:
            break


@SETTINGS
@given(data=st.data())
def test_features_and_heuristic_match_reference(data):
    n = data.draw(st.sampled_from([1, 64]))
    bs = [data.draw(boards()) for _ in range(n)]
    lines = np.array(data.draw(st.lists(st.integers(0, 8), min_size=n, max_size=n)))
    dead = np.array(data.draw(st.lists(st.booleans(), min_size=n, max_size=n)))
    penalty = data.draw(st.sampled_from([100.0, 0.0, 7.5]))
    stack = np.stack(bs)
    holes, height, bump, max_h = T.features(stack)
    plain = T.heuristic_score(stack, lines)
    default_death = T.heuristic_score(stack, lines, dead)
    with_death = T.heuristic_score(stack, lines, dead, penalty)
    rows = T.pack_rows(stack)
    np.testing.assert_array_equal(T.heuristic_score_rows(rows, lines, dead, penalty), with_death)
    for k, b in enumerate(bs):
        lb = ref.to_lists(b)
        assert (int(holes[k]), int(height[k]), int(bump[k]), int(max_h[k])) == ref.features(lb)
        assert plain[k] == pytest.approx(ref.heuristic_score(lb, int(lines[k])), abs=1e-9)
        assert default_death[k] == pytest.approx(
            ref.heuristic_score(lb, int(lines[k]), bool(dead[k]), 100.0), abs=1e-9)
        assert with_death[k] == pytest.approx(
            ref.heuristic_score(lb, int(lines[k]), bool(dead[k]), penalty), abs=1e-9)


@SETTINGS
@given(data=st.data())
def test_row_mask_variants_agree_with_bool_api(data):
    n = data.draw(st.sampled_from([1, 64]))
    bs = np.stack([data.draw(boards()) for _ in range(n)])
    ps = np.array(data.draw(st.lists(pieces, min_size=n, max_size=n)))
    rows = T.pack_rows(bs)
    assert rows.shape == (n, 20)
    np.testing.assert_array_equal(T.unpack_rows(rows), bs)
    np.testing.assert_array_equal(T.valid_mask_rows(rows, ps), T.valid_mask(bs, ps))
    for f_rows, f_bool in zip(T.features_rows(rows), T.features(bs), strict=True):
        np.testing.assert_array_equal(f_rows, f_bool)


def test_engine_does_not_modify_its_inputs():
    rng = np.random.default_rng(7)
    bs = rng.random((8, 20, 10)) < 0.3
    bs[:, :4] = False
    ps = rng.integers(0, 7, size=8)
    acts = np.zeros(8, dtype=np.int64)  # r = 0, x = 0 is feasible for every piece on these
    keep_b, keep_p = bs.copy(), ps.copy()
    T.valid_mask(bs, ps)
    T.place(bs, ps, acts)
    T.features(bs)
    rows = T.pack_rows(bs)
    keep_rows = rows.copy()
    T.place_rows(rows, ps, acts)
    np.testing.assert_array_equal(bs, keep_b)
    np.testing.assert_array_equal(ps, keep_p)
    np.testing.assert_array_equal(rows, keep_rows)


def test_reference_masks_equal_engine_rotation_table():
    """The engine's piece table is DESIGN's (same masks, same rotation order)."""
    for p in range(7):
        assert len(T.ROTATIONS[p]) == ref.n_rotations(p)
        for r in range(ref.n_rotations(p)):
            np.testing.assert_array_equal(T.ROTATIONS[p][r], np.array(ref.rotation_mask(p, r)))
    assert T.PIECE_NAMES == "IJLOSZT"


# --------------------------------------------------------------------------- hand-made boards
def empty() -> np.ndarray:
    return np.zeros((20, 10), dtype=bool)


def masks():
    for p in range(7):
        for r in range(ref.n_rotations(p)):
            yield p, r, np.array(ref.rotation_mask(p, r))


@pytest.mark.parametrize("p,r,mask", list(masks()))
def test_empty_board_walls_and_landing(p, r, mask):
    h, w = mask.shape
    valid = T.valid_mask(empty()[None], np.array([p]))[0]
    for x in range(10):
        assert valid[r * 10 + x] == (x + w <= 10), f"x={x} width {w}"
    feasible = [r * 10 + x for x in range(11 - w)]
    out, lines, over = T.place(np.stack([empty()] * len(feasible)),
                               np.full(len(feasible), p), np.array(feasible))
    for k, x in enumerate(range(11 - w)):
        want = empty()
        want[20 - h:, x:x + w] = mask  # rests on the floor
        np.testing.assert_array_equal(out[k], want)
    assert not lines.any() and not over.any()


@pytest.mark.parametrize("p", range(7))
def test_rotations_past_the_count_are_infeasible(p):
    valid = T.valid_mask(empty()[None], np.array([p]))[0]
    for r in range(ref.n_rotations(p), 4):
        assert not valid[r * 10:(r + 1) * 10].any()


@pytest.mark.parametrize("p,r,mask", list(masks()))
def test_top_collisions(p, r, mask):
    """A filled cell under any piece cell at the top position blocks the action; one in an
    empty cell of the bounding box, or just below it, does not."""
    h, w = mask.shape
    for x in (0, 10 - w):
        a = r * 10 + x
        for i in range(h):
            for j in range(w):
                board = empty()
                board[i, x + j] = True
                ok = bool(T.valid_mask(board[None], np.array([p]))[0, a])
                assert ok == (not mask[i, j]), (i, j, x)
                if ok:
                    check = ref.place(ref.to_lists(board), p, a)
                    out, _, over = T.place(board[None], np.array([p]), np.array([a]))
                    np.testing.assert_array_equal(out[0], ref.to_array(check[0]))
                    assert bool(over[0]) == check[2]
        if h < 20:
            board = empty()
            board[h, x:x + w] = True  # right below the top position: feasible, stays there
            assert T.valid_mask(board[None], np.array([p]))[0, a]
            out, lines, over = T.place(board[None], np.array([p]), np.array([a]))
            want = board.copy()
            want[:h, x:x + w] |= mask
            np.testing.assert_array_equal(out[0], want)
            assert bool(over[0])  # the piece locked in row 0


def test_no_sliding_under_an_overhang():
    board = empty()
    board[10, 0:3] = True  # a roof over columns 0..2 with empty space below
    out, _, _ = T.place(board[None], np.array([3]), np.array([0]))  # O at x=0
    assert out[0, 8:10, 0:2].all() and not out[0, 11:, :].any()


def line_clear_board(k: int) -> np.ndarray:
    """Rows 16..19 filled except column 0; the lowest k of them also have column 9,
    the others do not; row 15 holds a marker at column 3."""
    board = empty()
    board[16:20, 1:9] = True
    board[20 - k:20, 9] = True
    board[15, 3] = True
    return board


@pytest.mark.parametrize("k", [1, 2, 3, 4])
def test_one_to_four_line_clears(k):
    board = line_clear_board(k)
    vertical_i = 10  # I, rotation 1, x = 0
    out, lines, over = T.place(board[None], np.array([0]), np.array([vertical_i]))
    assert int(lines[0]) == k and not over[0]
    want = empty()
    want[16 + k:20, 0:9] = True  # the 4 - k partial rows, now with column 0, moved down
    want[15 + k, 3] = True
    np.testing.assert_array_equal(out[0], want)
    game = T.TetrisGame(0, 0)
    game.rows = T.pack_rows(board[None])
    game.piece = 0
    res = game.step(vertical_i)
    assert (res.lines, res.points) == (k, {1: 2, 2: 5, 3: 15, 4: 60}[k])
    assert game.score == res.points and game.lines == k and game.steps == 1
    assert res.reward == pytest.approx(res.points + 0.2)


def test_points_table():
    assert T.POINTS.tolist() == [0, 2, 5, 15, 60]


def test_non_adjacent_rows_clear_and_the_rest_keeps_order():
    board = empty()
    board[16:20, 1:10] = True
    board[16, 5] = False
    board[18, 7] = False  # rows 17 and 19 complete with the I, 16 and 18 do not
    out, lines, _ = T.place(board[None], np.array([0]), np.array([10]))
    assert int(lines[0]) == 2
    want = empty()
    want[18] = board[16]
    want[19] = board[18]
    want[18:20, 0] = True
    np.testing.assert_array_equal(out[0], want)


# --------------------------------------------------------------------------- the real game
def game_with(board: np.ndarray, piece: int, next_piece: int, max_steps: int = 2000):
    game = T.TetrisGame(0, 0, max_steps)
    game.rows = T.pack_rows(board[None])
    game.piece, game.next_piece = piece, next_piece
    return game


def test_game_over_when_row0_filled_after_clearing():
    board = empty()
    board[4:20, 0] = True
    game = game_with(board, 0, 3)  # vertical I in column 0 reaches row 0; next O fits
    res = game.step(10)
    assert res.done and res.termination == "game_over" == game.termination
    assert res.reward == pytest.approx(0 + 0.2 - 10)
    assert game.steps == 1
    with pytest.raises(RuntimeError):
        game.step(0)


def test_row0_cleared_is_not_game_over():
    board = empty()
    board[0, 4:10] = True
    board[1, 0:4] = True  # the I cannot go below row 0, completes it, and it is cleared
    game = game_with(board, 0, 3)
    assert game.valid_actions()[0]
    res = game.step(0)
    assert (res.lines, res.points) == (1, 2)
    assert not res.done and game.termination is None
    want = empty()
    want[1, 0:4] = True
    np.testing.assert_array_equal(game.board, want)


def next_piece_blocked_board() -> np.ndarray:
    board = empty()
    board[1, [3, 5, 7, 9]] = True
    board[5:20, 1] = True
    return board


def test_game_over_when_next_piece_has_no_feasible_action():
    game = game_with(next_piece_blocked_board(), 0, 3)  # vertical I at x=1 fills (1, 1)
    res = game.step(11)
    assert not game.board[0].any()  # row 0 is empty: the second rule ends it
    assert not T.valid_mask(game.board[None], np.array([3])).any()
    assert res.done and res.termination == "game_over"
    assert res.reward == pytest.approx(0.2 - 10)


def test_same_board_with_a_fitting_next_piece_goes_on():
    game = game_with(next_piece_blocked_board(), 0, 0)  # a horizontal I fits in row 0
    res = game.step(11)
    assert not res.done and game.termination is None
    assert res.reward == pytest.approx(0.2)


def test_max_steps_termination():
    game = T.TetrisGame(3, 1, max_steps=3)
    for i in range(3):
        assert not game.done
        res = game.step(int(np.flatnonzero(game.valid_actions())[0]))
        assert res.done == (i == 2)
    assert game.termination == "max_steps" and game.steps == 3


def test_game_ending_last_placement_is_game_over_not_max_steps():
    board = empty()
    board[4:20, 0] = True
    game = game_with(board, 0, 3, max_steps=1)
    res = game.step(10)
    assert res.termination == "game_over" and game.steps == 1
    assert res.reward == pytest.approx(0.2 - 10)


@pytest.mark.parametrize("action", [39, 9, 0])  # O: r = 3; x + width > 10; collision at top
def test_infeasible_action_ends_without_placement(action):
    board = empty()
    board[0, 0] = True  # blocks O (piece 3) at x = 0 and nothing else
    game = game_with(board, 3, 3)
    assert game.valid_actions().tolist() == [x in range(1, 9) for x in range(40)]
    before = game.rows.copy()
    res = game.step(action)
    assert res.done and res.termination == "infeasible_action" == game.termination
    assert game.steps == 0 and game.score == 0 and res.points == 0
    np.testing.assert_array_equal(game.rows, before)


def test_rl_reward_is_points_plus_0_2():
    game = T.TetrisGame(5, 2)
    for _ in range(30):
        a = int(np.flatnonzero(game.valid_actions())[-1])
        res = game.step(a)
        want = T.POINTS[res.lines] + 0.2 - (10.0 if res.termination == "game_over" else 0.0)
        assert res.reward == pytest.approx(want)
        if res.done:
            break


# --------------------------------------------------------------------------- random numbers
def piece_sequence(seed: int, episode: int, n: int, pick) -> list[int]:
    game = T.TetrisGame(seed, episode, max_steps=10**6)
    seq = [game.piece, game.next_piece]
    while len(seq) < n and not game.done:
        game.step(pick(game))
        seq.append(game.next_piece)
    return seq


def first_feasible(game) -> int:
    return int(np.flatnonzero(game.valid_actions())[0])


def last_feasible(game) -> int:
    return int(np.flatnonzero(game.valid_actions())[-1])


def test_common_random_numbers():
    a = piece_sequence(0, 3, 12, first_feasible)
    b = piece_sequence(0, 3, 12, last_feasible)  # different play, same pieces
    n = min(len(a), len(b))
    assert n >= 8 and a[:n] == b[:n]
    rng = T.episode_rng(0, 3)
    assert a[:n] == [int(rng.integers(7)) for _ in range(n)]
    g1, g2 = T.TetrisGame(0, 3), T.TetrisGame(0, 3)
    assert [int(g1.rng.integers(7)) for _ in range(50)] == \
        [int(g2.rng.integers(7)) for _ in range(50)]


def test_different_episodes_and_seeds_differ():
    draws = {}
    for seed, ep in [(0, 0), (0, 1), (0, 2), (1, 0), (1, 1)]:
        rng = T.episode_rng(seed, ep)
        draws[seed, ep] = tuple(int(rng.integers(7)) for _ in range(40))
    assert len(set(draws.values())) == len(draws)


def test_pieces_are_uniform():
    rng = T.episode_rng(0, 0)
    counts = np.bincount(rng.integers(7, size=7000), minlength=7)
    assert counts.min() > 850 and counts.max() < 1150


# --------------------------------------------------------------------------- board bytes
@SETTINGS
@given(board=boards())
def test_pack_board_bytes_is_packbits_row_major(board):
    blob = T.pack_board_bytes(board)
    assert isinstance(blob, bytes) and len(blob) == 25
    assert blob == np.packbits(board.reshape(-1)).tobytes()
    np.testing.assert_array_equal(T.unpack_board_bytes(blob), board)


def test_pack_board_bytes_layout():
    board = empty()
    board[0, 0] = True  # first cell -> most significant bit of byte 0
    board[0, 8] = True  # index 8 -> MSB of byte 1 (row-major, top row first)
    board[19, 9] = True  # index 199 = 8 * 24 + 7 -> least significant bit of byte 24
    blob = T.pack_board_bytes(board)
    assert blob[0] == 0x80 and blob[1] == 0x80 and blob[24] == 0x01
    assert sum(bin(b).count("1") for b in blob) == 3
