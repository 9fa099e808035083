"""Milliseconds per decision of the v2 sampler (``sample_plans_v2``), one thread, fp32.

An untrained ``PlanModelV2`` at the default size (d 128, 2 layers, ff 256) samples K
candidates of horizon H under M imagined futures on mid-game boards (about 50
placements of heuristic-greedy play with some random moves, stacks at most 12 high). Each
(K, H, M) is timed ``--reps`` times per board; the table gives the median and the 10th
and 90th percentiles over all calls, the token rows through the model per decision, and
the matrix-product floor: those rows' FLOPs in the blocks' four products at the rate
these products reach here, measured in the same run (on a shared machine the absolute
times move with the load; the floor moves with them).

    .venv/bin/python benchmarks/v2_forward.py [--reps 25] [--boards 4] [--json]
"""

from __future__ import annotations

import argparse
import json
import os
import time

import numpy as np
import torch
import torch.nn.functional as F

from difftetris_cli.game import engine as T
from difftetris_cli.planning.causal.model import PlanModelV2, PlanModelV2Config
from difftetris_cli.planning.causal.sampler import sample_plans_v2

GRID = ((64, 4, 2), (64, 8, 2), (16, 8, 2), (64, 4, 4))
"""(K, H, M) timed."""


def mid_game_boards(n: int, placements: int = 50, seed: int = 0,
                    max_height: int = 12) -> list[np.ndarray]:
    """``n`` boards ``(1, 20)`` after ``placements`` placements: the section-2 heuristic's
    best placement, a random feasible one one time in ten. Games that die or end above
    ``max_height`` are replayed with the next seed (mid-game boards, not dying ones)."""
    out, s = [], 0
    while len(out) < n:
        rng = np.random.default_rng([seed, s])
        s += 1
        rows = np.zeros((1, T.ROWS), np.int32)
        for _ in range(placements):
            piece = int(rng.integers(T.N_PIECES))
            feas = np.flatnonzero(T.valid_mask_rows(rows, np.array([piece]))[0])
            if feas.size == 0:
                break
            cand, lines, over = T.place_rows(np.repeat(rows, feas.size, 0),
                                             np.full(feas.size, piece), feas)
            score = T.heuristic_score_rows(cand, lines, over)
            i = int(np.argmax(score)) if rng.random() < 0.9 else int(rng.integers(feas.size))
            if over[i]:
                break
            rows = cand[i:i + 1]
        else:
            if T.column_heights_rows(rows).max() <= max_height:
                out.append(rows)
    return out


def matmul_rate(cfg: PlanModelV2Config, rows: int = 128, seconds: float = 0.5) -> float:
    """FLOP/s of one block's four products (qkv, proj, fc1, fc2) at ``rows`` rows."""
    d, f = cfg.d_model, cfg.d_ff
    shapes = [(d, 3 * d), (d, d), (d, f), (f, d)]
    g = torch.Generator().manual_seed(0)
    acts = {i: torch.randn(rows, i, generator=g) for i, _ in shapes}
    mats = [(torch.randn(o, i, generator=g), torch.randn(o, generator=g)) for i, o in shapes]
    flops = 2 * rows * sum(i * o for i, o in shapes)
    with torch.inference_mode():
        n, t0 = 0, time.perf_counter()
        while time.perf_counter() - t0 < seconds:
            for w, b in mats:
                F.linear(acts[w.shape[1]], w, b)
            n += 1
    return n * flops / (time.perf_counter() - t0)


def decision_flops(cfg: PlanModelV2Config, token_rows: float) -> float:
    """Matrix-product FLOPs of ``token_rows`` tokens through the blocks and the head."""
    d, f = cfg.d_model, cfg.d_ff
    per_token = cfg.n_layers * (d * 3 * d + d * d + 2 * d * f) + d * T.N_ACTIONS
    return 2.0 * token_rows * per_token


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--reps", type=int, default=25, help="timed calls per board and setting")
    ap.add_argument("--boards", type=int, default=4, help="mid-game boards")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--json", action="store_true", help="one JSON object instead of a table")
    args = ap.parse_args(argv)
    torch.set_num_threads(1)
    torch.manual_seed(args.seed)
    cfg = PlanModelV2Config()
    model = PlanModelV2(cfg).eval()
    boards = mid_game_boards(args.boards, seed=args.seed)
    rate = matmul_rate(cfg)
    results = []
    for K, H, M in GRID:
        rng = np.random.default_rng([args.seed, K, H, M])
        times, token_rows, n_exist = [], [], []
        for rows in boards:
            for rep in range(args.reps + 3):
                c, n = (int(x) for x in rng.integers(T.N_PIECES, size=2))
                futures = rng.integers(T.N_PIECES, size=(M, H))
                gen = np.random.default_rng([args.seed, rep])
                t0 = time.perf_counter()
                plans = sample_plans_v2(model, rows, c, n, K, H, 1.0, gen, futures)
                dt = time.perf_counter() - t0
                if rep >= 3:  # warm-up calls are not timed
                    times.append(dt * 1e3)
                    token_rows.append(plans.forward_rows)
                    n_exist.append(int(plans.exists.sum()))
        ms = np.array(times)
        rows_mean = float(np.mean(token_rows))
        results.append({
            "K": K, "H": H, "M": M, "median_ms": round(float(np.median(ms)), 2),
            "p10_ms": round(float(np.percentile(ms, 10)), 2),
            "p90_ms": round(float(np.percentile(ms, 90)), 2),
            "token_rows": round(rows_mean, 1), "candidates": round(float(np.mean(n_exist)), 1),
            "matmul_floor_ms": round(decision_flops(cfg, rows_mean) / rate * 1e3, 2),
        })
    load = os.getloadavg()[0]  # other processes on the machine move every number here
    if args.json:
        print(json.dumps({"threads": 1, "matmul_gflops": round(rate / 1e9, 1),
                          "load_average_1min": round(load, 2),
                          "boards": args.boards, "reps": args.reps, "results": results}))
        return
    print(f"sample_plans_v2, untrained PlanModelV2 {cfg.d_model}d x {cfg.n_layers} layers, "
          f"fp32, 1 thread; {args.boards} boards x {args.reps} calls; "
          f"matmul rate {rate / 1e9:.0f} GFLOP/s; load average {load:.2f} "
          f"on {os.cpu_count()} cores")
    print("|  K |  H |  M | median ms | p10 ms | p90 ms | token rows | candidates "
          "| matmul floor ms |")
    print("|---:|---:|---:|---:|---:|---:|---:|---:|---:|")
    for r in results:
        print(f"| {r['K']:2d} | {r['H']:2d} | {r['M']:2d} | {r['median_ms']:9.2f} | "
              f"{r['p10_ms']:6.2f} | {r['p90_ms']:6.2f} | {r['token_rows']:10.1f} | "
              f"{r['candidates']:10.1f} | {r['matmul_floor_ms']:15.2f} |")


if __name__ == "__main__":
    main()
