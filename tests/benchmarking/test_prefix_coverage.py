"""benchmarks/prefix_coverage.py searches every pair of the known pieces:

* the pairs are every feasible (first, second) placement, checked against a slow loop over
  the engine's one-board placement, with the pairs that end the game marked dead;
* the value lost is 0 for the best pair's first placement and the gap to the best for any
  other, as the search values them;
* end to end on a recorded run, a run whose every decision is the search's best over all
  pairs loses nothing.
"""

from __future__ import annotations

import json

import numpy as np
import pytest
from helpers import NoRegistry, benchmark_script, some_boards

from difftetris_cli.game import engine as T
from difftetris_cli.game.expert import use_tetris_weights
from difftetris_cli.game.score import expectimax_values


@pytest.fixture(scope="module")
def pc():
    with benchmark_script("prefix_coverage") as mod:
        use_tetris_weights("fitted-fast")
        yield mod
        use_tetris_weights(None)


def slow_pairs(board: np.ndarray, piece: int, next_piece: int) -> dict[tuple[int, int], bool]:
    """(first, second) -> dead, by the engine's one-board ``placement`` in two loops."""
    out = {}
    for a in range(T.N_ACTIONS):
        p = T.placement(board, piece, a)
        if not p["feasible"]:
            continue
        if p["after"][0].any():  # a top-out: the game ends at the first placement
            out[(a, -1)] = True
            continue
        seconds = [b for b in range(T.N_ACTIONS) if T.placement(p["after"], next_piece,
                                                                 b)["feasible"]]
        if not seconds:
            out[(a, -1)] = True
        for b in seconds:
            out[(a, b)] = bool(T.placement(p["after"], next_piece, b)["after"][0].any())
    return out


@pytest.mark.parametrize("k", [3, 17, 38])
def test_every_feasible_pair_with_its_death(pc, k):
    rows = some_boards(40, seed=2)[k:k + 1]
    board = T.unpack_rows(rows)[0]
    for piece, nxt in [(0, 3), (4, 6), (2, 1)]:
        pairs, dead = pc.all_pairs(rows, piece, nxt)
        got = {(int(a), int(b)): bool(d) for (a, b), d in zip(pairs, dead, strict=True)}
        assert got == slow_pairs(board, piece, nxt)
        assert len(got) == pairs.shape[0]  # no pair twice


def test_a_tall_board_has_dead_pairs(pc):
    rows = np.zeros((1, T.ROWS), np.int32)
    rows[0, 2:] = (1 << T.COLS) - 2  # 18 rows full but column 0: an I there clears 4
    pairs, dead = pc.all_pairs(rows, 6, 6)
    assert dead.any() and not dead.all()
    board = T.unpack_rows(rows)[0]
    assert {(int(a), int(b)): bool(d) for (a, b), d in zip(pairs, dead, strict=True)} == \
        slow_pairs(board, 6, 6)


def best_first(pc, rows, piece: int, nxt: int) -> int:
    """The search's best pair's first placement over every pair (-1: no pair)."""
    pairs, dead = pc.all_pairs(rows, piece, nxt)
    if pairs.size == 0:
        return -1
    v = expectimax_values(rows, pairs, np.array([piece, nxt]), dead, 100.0, 16, depth=2,
                          width=2)
    return int(pairs[np.argmax(v), 0])


def test_the_value_lost_is_the_gap_to_the_best(pc):
    rows = some_boards(30, seed=6)[25:26]
    piece, nxt = 5, 2
    pairs, dead = pc.all_pairs(rows, piece, nxt)
    v = expectimax_values(rows, pairs, np.array([piece, nxt]), dead, 100.0, 16, depth=2,
                          width=2)
    best_first = int(pairs[np.argmax(v), 0])
    first, gap = pc.lost(rows, piece, nxt, best_first, 4, 16, 100.0)
    assert (first, gap) == (best_first, 0.0)
    worst_first = int(pairs[np.argmin(v), 0])
    first, gap = pc.lost(rows, piece, nxt, worst_first, 4, 16, 100.0)
    assert first == best_first
    assert gap == pytest.approx(v.max() - v[pairs[:, 0] == worst_first].max())
    assert gap > 0


def test_a_run_of_the_best_pairs_loses_nothing(pc, tmp_path, monkeypatch, capsys):
    rows = some_boards(12, seed=8)
    rng = np.random.default_rng(0)
    piece, nxt = rng.integers(T.N_PIECES, size=12), rng.integers(T.N_PIECES, size=12)
    best = np.array([best_first(pc, rows[k:k + 1], int(piece[k]), int(nxt[k]))
                     for k in range(12)])
    keep = best >= 0
    played = {"boards": rows[keep], "piece": piece[keep], "next_piece": nxt[keep],
              "action": best[keep]}
    monkeypatch.setattr(pc, "load", lambda registry, run_id: played)
    monkeypatch.setattr(pc, "resolve_run", lambda registry, label: {"run_id": "r"})
    monkeypatch.setattr(pc, "Registry", NoRegistry)
    assert pc.main(["--db", "x.db", "--label", "r", "--tetris-weights", "fitted-fast",
                    "--states", "50"]) == 0
    report = json.loads(capsys.readouterr().out)
    assert report["decisions"] == int(keep.sum())
    assert report["best first placement the one played"] == 1.0
    assert report["value lost, mean"] == 0.0
