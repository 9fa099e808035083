"""What the piece sequence alone allows: a tetris-only player with a perfect stack.

A fluid model of the well strategy, to read the tetris share against. The nine columns
outside the well are one perfectly packed stack of ``s`` rows (cells / 9: no holes, every
piece fits), so the only thing that can stop a tetris is the piece sequence itself:

* an I that arrives with ``s >= 4`` makes a tetris (60 points, ``s -= 4``);
* above the bail height ``B`` any other piece goes into the well: a J or L (three of its
  cells in the well column) clears 3 rows (15 points), an O, S, Z or T clears 2 (5 points),
  its cells outside the well added to the stack;
* every other piece lies on the stack (``s += 4/9``); the game ends when ``s`` passes
  ``--death-rows``.

The pieces are the game's (``engine.episode_rng``: episode i of ``--seed`` sees the
pieces ``eval --seed`` plays). Nothing here is a player: a real stack has holes and
misfits, and the bail height of a real board is its tallest column, not its mean fill.
It says how far droughts of I pieces alone hold the tetris share down.

    .venv/bin/python benchmarks/fluid_bound.py --episodes 20 --seed 0 --bail 8 10 12 14
"""

from __future__ import annotations

import argparse
import json

import numpy as np

from difftetris_cli.game import engine as T

I_PIECE, J_PIECE, L_PIECE = 0, 1, 2


def play(pieces: np.ndarray, bail: float, death_rows: float) -> dict[str, np.ndarray]:
    """The fluid model on ``pieces (E, N)`` (one row per episode), all episodes at once.
    Returns per episode: score, lines, tetris lines, steps, and whether it died."""
    e_n, n = pieces.shape
    s = np.zeros(e_n)
    score = np.zeros(e_n, np.int64)
    lines = np.zeros(e_n, np.int64)
    tetris = np.zeros(e_n, np.int64)
    steps = np.zeros(e_n, np.int64)
    alive = np.ones(e_n, bool)
    for t in range(n):
        p = pieces[:, t]
        tet = alive & (p == I_PIECE) & (s >= 4)
        bail_now = alive & ~tet & (s > bail) & (p != I_PIECE)
        three = bail_now & ((p == J_PIECE) | (p == L_PIECE))
        two = bail_now & ~three
        lay = alive & ~tet & ~bail_now
        s = np.where(tet, s - 4, s)
        s = np.where(three, s - 3 + 1 / 9, s)
        s = np.where(two, s - 2 + 2 / 9, s)
        s = np.where(lay, s + 4 / 9, s)
        score += 60 * tet + 15 * three + 5 * two
        lines += 4 * tet + 3 * three + 2 * two
        tetris += 4 * tet
        steps += alive
        alive &= s <= death_rows
    return {"score": score, "lines": lines, "tetris_lines": tetris, "steps": steps,
            "died": ~alive}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--episodes", type=int, default=20)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--max-steps", type=int, default=2000)
    ap.add_argument("--bail", type=float, nargs="+", default=[8.0, 10.0, 12.0, 14.0],
                    help="bail heights B (rows of mean fill)")
    ap.add_argument("--death-rows", type=float, default=18.0)
    args = ap.parse_args()
    pieces = np.empty((args.episodes, args.max_steps), np.int64)
    for e in range(args.episodes):
        rng = T.episode_rng(args.seed, e)
        pieces[e] = [rng.integers(T.N_PIECES) for _ in range(args.max_steps)]
    for b in args.bail:
        r = play(pieces, b, args.death_rows)
        print(json.dumps({
            "bail": b, "episodes": args.episodes, "seed": args.seed,
            "mean_score": float(r["score"].mean()),
            "tetris_share": round(float(r["tetris_lines"].sum() / max(1, r["lines"].sum())), 4),
            "died": int(r["died"].sum())}))


if __name__ == "__main__":
    main()
