"""A cost model of a causal decision: ms as a function of K, H and M, fitted to a grid.

    .venv/bin/python benchmarks/cost_model.py [--denoiser v2] [--decisions 15] [--json F]

Times ``bench`` (1 thread, fp32, the bench's fixed states) on K in (16, 64, 256), H in
(2, 4, 8), M in (1, 4) with the heuristic rerank, then fits by least squares

    ms = a + b * H + c * (K * M * (H - 2)) + d * K

(a fixed cost per decision, a per-position cost, the tail's per candidate-step cost, the
beam's per-candidate cost) and prints the coefficients, each point's measured and fitted
ms, and the fit's worst relative error. Say whether the machine was idle when you quote it.
"""

from __future__ import annotations

import argparse
import itertools
import json

import numpy as np

from difftetris_cli.benchmarking.bench import (
    BenchConfig,
    load_bench_denoiser,
    realistic_states,
    run_bench,
)


def features(K: int, H: int, M: int) -> list[float]:
    return [1.0, float(H), float(K * M * max(H - 2, 0)), float(K)]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--denoiser", default="v2")
    ap.add_argument("--decisions", type=int, default=15)
    ap.add_argument("--json", default=None, help="write the grid and the fit here")
    args = ap.parse_args()
    model, source, arch = load_bench_denoiser(args.denoiser)
    states = realistic_states(args.decisions, 0)
    grid = []
    for K, H, M in itertools.product((16, 64, 256), (2, 4, 8), (1, 4)):
        if H <= 2 and M > 1:  # no tail: the futures play no part
            continue
        cfg = BenchConfig(denoiser=args.denoiser, K=K, H=H, futures=M, rerank="heuristic",
                          decisions=args.decisions, sequential=False)
        r = run_bench(cfg, model=model, source=source, arch=arch, states=states,
                      progress=None)
        grid.append({"K": K, "H": H, "M": M, "ms": r["batched_ms"],
                     "cpu_ms": r.get("batched_cpu_ms")})
        print(f"K={K:4d} H={H} M={M}: {r['batched_ms']:7.2f} ms", flush=True)
    X = np.array([features(g["K"], g["H"], g["M"]) for g in grid])
    y = np.array([g["ms"] for g in grid])
    coef, *_ = np.linalg.lstsq(X, y, rcond=None)
    fit = X @ coef
    worst = float(np.max(np.abs(fit - y) / y))
    names = ("fixed ms", "ms per position", "ms per tail candidate-step", "ms per candidate")
    print("fit: " + ", ".join(f"{n} {c:.4f}" for n, c in zip(names, coef, strict=True)))
    print(f"worst relative error {worst:.1%}")
    for g, f in zip(grid, fit, strict=True):
        g["fit_ms"] = float(f)
    if args.json:
        with open(args.json, "w") as fh:
            json.dump({"denoiser": args.denoiser, "grid": grid,
                       "coef": dict(zip(names, map(float, coef), strict=True)),
                       "worst_rel_error": worst}, fh, indent=2)


if __name__ == "__main__":
    main()
