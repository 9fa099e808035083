"""Which decisions a deeper search changes, and how: on the recorded states of a run, the
teacher's candidate set (every feasible two-placement prefix) valued by the expectimax ply
(depth 1, what ``--H 2 --tail expectimax`` and the teacher look at) and by the search one
piece deeper (depth 2, ``--H 4 --tail search``), with the run's evaluation.

For a sample of the run's decisions it reports how often the two choose a different first
placement, and, where they differ, what each choice does on the real board: the lines it
clears (and whether they are a tetris), the cells it puts in the well column, the holes it
makes, and the rows ready for a tetris it leaves (``wasted_tetrises.ready_rows``); by the
stack's height and by the current piece.

    .venv/bin/python benchmarks/search_disagreements.py --db data/horizon.db \\
        --label "Search (H=4), surface, 20 episodes" --tetris-weights surface --sample 3000
"""

from __future__ import annotations

import argparse
import json

import numpy as np
from wasted_tetrises import WELL, holes, ready_rows

from difftetris_cli.analysis.compare import resolve_run
from difftetris_cli.game import engine as T
from difftetris_cli.game import expert as X
from difftetris_cli.game.score import expectimax_values
from difftetris_cli.runs.registry import Registry

PENALTY = T.DEFAULT_DEATH_PENALTY


def prefixes(rows: np.ndarray, piece: int, nxt: int) -> tuple[np.ndarray, np.ndarray]:
    """Every feasible (a1, a2) from ``rows (1, 20)``; a first placement that ends the game
    or leaves the next piece nowhere is (a1, -1) and dead."""
    first = np.flatnonzero(T.valid_mask_rows(rows, np.array([piece]))[0])
    after, _, over = T.place_rows(np.repeat(rows, first.size, axis=0),
                                  np.full(first.size, piece), first)
    second = T.valid_mask_rows(after, np.full(first.size, nxt))
    out, dead = [], []
    for j, a1 in enumerate(first):
        a2s = np.flatnonzero(second[j])
        if over[j] or a2s.size == 0:
            out.append([a1, -1])
            dead.append(True)
            continue
        out2 = T.place_rows(np.repeat(after[j: j + 1], a2s.size, axis=0),
                            np.full(a2s.size, nxt), a2s)[2]
        out.extend([a1, a2] for a2 in a2s)
        dead.extend(bool(o) for o in out2)
    return np.array(out, dtype=np.int64), np.array(dead)


def first_choice(rows, piece, nxt, depth, top) -> int:
    prefix, dead = prefixes(rows, piece, nxt)
    v = expectimax_values(rows, prefix, np.array([piece, nxt]), dead, PENALTY, top,
                          depth=depth)
    return int(prefix[int(np.argmax(v)), 0])


def effects(rows, piece, action) -> dict[str, float]:
    after, lines, _ = T.place_rows(rows, np.array([piece]), np.array([action]))
    cells = T.PIECE_ROWS[piece, action]
    return {"lines": int(lines[0]), "tetris": int(lines[0] == 4),
            "small clear": int(0 < lines[0] < 4),
            "well cells": int(sum(((int(r) >> WELL) & 1) for r in cells)),
            "holes made": int(max(0, holes(after)[0] - holes(rows)[0])),
            "ready rows after": int(ready_rows(after)[0])}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--db", required=True)
    ap.add_argument("--label", required=True)
    ap.add_argument("--tetris-weights", default=None, help="NAME or FILE (eval's option)")
    ap.add_argument("--sample", type=int, default=2000)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    params = X.use_tetris_weights(X.tetris_weights_file(args.tetris_weights)
                                  if args.tetris_weights else None)
    with Registry(args.db, create=False) as registry:
        run_id = resolve_run(registry, args.label)["run_id"]
        recs = list(registry.db.query(
            "SELECT board, piece, next_piece FROM decisions WHERE run_id = ? "
            "ORDER BY episode, step", [run_id]))
    pick = np.sort(np.random.default_rng(args.seed).choice(
        len(recs), size=min(args.sample, len(recs)), replace=False))
    height_bands = ((0, 5), (6, 9), (10, 12), (13, T.ROWS))
    n_by = {b: [0, 0] for b in height_bands}
    by_piece = np.zeros((T.N_PIECES, 2), dtype=np.int64)
    sums = {"depth 1": {}, "depth 2": {}}
    for i in pick:
        r = recs[i]
        rows = T.pack_rows(T.unpack_board_bytes(r["board"])[None])
        piece, nxt = int(r["piece"]), int(r["next_piece"])
        one = first_choice(rows, piece, nxt, 1, params.expectimax_plans)
        two = first_choice(rows, piece, nxt, 2, params.expectimax_plans)
        h = int(X.stack_height(rows, WELL)[0])
        band = next(b for b in height_bands if b[0] <= h <= b[1])
        differ = one != two
        n_by[band][0] += 1
        n_by[band][1] += differ
        by_piece[piece] += (1, differ)
        if differ:
            for name, a in (("depth 1", one), ("depth 2", two)):
                for k, v in effects(rows, piece, a).items():
                    sums[name][k] = sums[name].get(k, 0) + v
    n_diff = sum(v[1] for v in n_by.values())
    out = {"label": args.label, "decisions": int(pick.size), "differ": int(n_diff),
           "differ share": round(n_diff / max(1, pick.size), 4),
           "differ share by stack height": {f"{lo}-{hi}": round(d / max(1, n), 3)
                                            for (lo, hi), (n, d) in n_by.items()},
           "differ share by piece": {T.PIECE_NAMES[p]: round(int(d) / max(1, int(n)), 3)
                                     for p, (n, d) in enumerate(by_piece)},
           "where they differ, per decision": {
               name: {k: round(v / max(1, n_diff), 3) for k, v in s.items()}
               for name, s in sums.items()}}
    print(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()
