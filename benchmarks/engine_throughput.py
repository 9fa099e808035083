"""Placements per second of the engine (``engine.valid_mask_rows`` + ``place_rows``).

On the bench's realistic boards (expert play at several stack heights, see
``difftetris_cli.game.states.realistic_states``), one "placement" is what a planner
does per candidate and horizon step: the feasibility mask of the piece on the
board, then the hard drop of one feasible action. Timed for a batch of B = 1
(one candidate at a time, the paper's way) and B = 64 (the K candidates of one
decision in one call). Prints one JSON object on stdout.

    .venv/bin/python benchmarks/engine_throughput.py [--seconds 2] [--states 48]
"""

from __future__ import annotations

import argparse
import json
import os
import time

import numpy as np

from difftetris_cli.benchmarking.bench import realistic_states
from difftetris_cli.game import engine as T


def batches(n_states: int, B: int, seed: int) -> list[tuple[np.ndarray, np.ndarray, np.ndarray]]:
    """``(rows (B,20), pieces (B,), feasible actions (B,))`` batches from the bench states."""
    states = realistic_states(n_states, seed)
    rng = np.random.default_rng([seed, B])
    out = []
    for _ in range(max(1, n_states)):
        pick = rng.integers(len(states), size=B)
        rows = np.concatenate([states[i].rows for i in pick]).astype(np.int32)
        pieces = rng.integers(T.N_PIECES, size=B)
        feas = T.valid_mask_rows(rows, pieces)
        keep = feas.any(axis=1)
        rows, pieces, feas = rows[keep], pieces[keep], feas[keep]
        if len(rows) == 0:
            continue
        actions = np.array([rng.choice(np.flatnonzero(f)) for f in feas])
        out.append((rows, pieces, actions))
    return out


def throughput(data: list[tuple[np.ndarray, np.ndarray, np.ndarray]], seconds: float) -> dict:
    """Repeat mask + place over ``data`` for about ``seconds``; placements per second."""
    placements, calls = 0, 0
    t0 = time.perf_counter()
    while time.perf_counter() - t0 < seconds:
        for rows, pieces, actions in data:
            T.valid_mask_rows(rows, pieces)
            T.place_rows(rows, pieces, actions)
            placements += len(rows)
            calls += 1
    elapsed = time.perf_counter() - t0
    return {"placements_per_s": round(placements / elapsed, 1),
            "us_per_call": round(elapsed / calls * 1e6, 2), "calls": calls}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=2.0, help="time per batch size")
    ap.add_argument("--states", type=int, default=48, help="realistic boards to draw from")
    ap.add_argument("--seed", type=int, default=0, help="seed of the boards and pieces")
    args = ap.parse_args()
    result = {"engine": "engine.valid_mask_rows + engine.place_rows",
              "cpu_count": os.cpu_count(), "numpy": np.__version__}
    for B in (1, 64):
        data = batches(args.states, B, args.seed)
        throughput(data[:2], 0.05)  # warm-up
        result[f"B{B}"] = throughput(data, args.seconds)
    print(json.dumps(result))


if __name__ == "__main__":
    main()
