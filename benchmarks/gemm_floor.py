"""The matrix-product floor of one planning decision on this CPU.

The denoiser's passes are almost all matrix products of a (tokens x d) activation with
the four weight matrices of each block (qkv d->3d, proj d->d, fc1 d->d_ff, fc2
d_ff->d). This script times exactly those products, alone, at the planner's shapes,
in fp32 and bf16, on one thread, and turns the sustained rate into the least time a
decision can take on this machine with this model:

    floor_ms = (matrix FLOPs of the decision's passes) / (measured FLOP rate)

The passes of a decision are the ones ``bench`` reports (``unique_rows_per_pass``
rows of H+1 tokens, H passes). Nothing else (attention, LayerNorm, GELU, sampling,
simulation) is counted, so the real planner can only be slower. Prints one JSON
object on stdout.

    .venv/bin/python benchmarks/gemm_floor.py [--K 64] [--H 8] [--rows-per-pass 46]
                                              [--denoiser PATH]

The shapes are those of ``--denoiser`` (default: v1, as in ``bench``).
"""

from __future__ import annotations

import argparse
import json
import time

import torch
import torch.nn.functional as F

from difftetris_cli.benchmarking.bench import load_bench_denoiser
from difftetris_cli.planning.maskgit.model import DenoiserConfig
from difftetris_cli.weights import BENCH_DENOISER


def block_shapes(cfg: DenoiserConfig) -> list[tuple[int, int]]:
    """(in, out) of the four matrix products of one block."""
    d, f = cfg.d_model, cfg.d_ff
    return [(d, 3 * d), (d, d), (d, f), (f, d)]


def matrix_flops(tokens: int, cfg: DenoiserConfig) -> int:
    """Multiply-add FLOPs (2 per MAC) of the blocks' products over ``tokens`` tokens."""
    return 2 * tokens * cfg.n_layers * sum(i * o for i, o in block_shapes(cfg))


def gemm_rate(tokens: int, cfg: DenoiserConfig, dtype: torch.dtype, seconds: float) -> float:
    """Sustained FLOP/s of one block's four products at ``tokens`` rows (one thread)."""
    gen = torch.Generator().manual_seed(0)
    acts = {i: torch.randn(tokens, i, generator=gen).to(dtype) for i, _ in block_shapes(cfg)}
    weights = [torch.randn(o, i, generator=gen).to(dtype) for i, o in block_shapes(cfg)]
    biases = [torch.randn(o, generator=gen).to(dtype) for _, o in block_shapes(cfg)]

    def block() -> None:
        for w, b in zip(weights, biases, strict=True):
            F.linear(acts[w.shape[1]], w, b)

    for _ in range(5):
        block()
    n, t0 = 0, time.perf_counter()
    while time.perf_counter() - t0 < seconds:
        block()
        n += 1
    elapsed = time.perf_counter() - t0
    return n * matrix_flops(tokens, cfg) / cfg.n_layers / elapsed


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--K", type=int, default=64)
    ap.add_argument("--H", type=int, default=8)
    ap.add_argument("--rows-per-pass", type=float, default=None,
                    help="mean unique rows per pass (bench's unique_rows_per_pass); "
                         "default K, i.e. no de-duplication")
    ap.add_argument("--seconds", type=float, default=2.0)
    ap.add_argument("--denoiser", default=BENCH_DENOISER,
                    help="v1 checkpoint (a name or a path) whose shapes to use")
    args = ap.parse_args(argv)
    old_threads = torch.get_num_threads()
    torch.set_num_threads(1)
    cfg = load_bench_denoiser(args.denoiser)[0].cfg
    rows = args.K if args.rows_per_pass is None else args.rows_per_pass
    tokens_per_decision = rows * (args.H + 1) * args.H
    flops = matrix_flops(1, cfg) * tokens_per_decision
    pass_tokens = args.K * (args.H + 1)
    out = {"K": args.K, "H": args.H, "rows_per_pass": rows,
           "matrix_gflop_per_decision": round(flops / 1e9, 3)}
    for name, dtype in (("fp32", torch.float32), ("bf16", torch.bfloat16)):
        rate = gemm_rate(pass_tokens, cfg, dtype, args.seconds)
        out[f"{name}_gflops"] = round(rate / 1e9, 1)
        out[f"{name}_floor_ms"] = round(flops / rate * 1e3, 2)
    torch.set_num_threads(old_threads)
    out["threads"] = 1
    out["torch"] = torch.__version__
    print(json.dumps(out))


if __name__ == "__main__":
    main()
