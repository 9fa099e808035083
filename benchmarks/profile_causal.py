"""Run the causal planner's decisions in a loop, for a profiler to watch (py-spy).

    .venv/bin/py-spy record -r 400 -f raw -o /tmp/v2.txt -- \\
        .venv/bin/python benchmarks/profile_causal.py --denoiser v2 --K 64 --H 8 --reps 20
    .venv/bin/python benchmarks/profile_causal.py ... --cprofile   # cProfile, by self time
    .venv/bin/python benchmarks/profile_causal.py --denoiser tetris --K 64 --H 4 \
        --rerank score --tail search --tetris-weights surface --parts   # the search planner

Builds the planner exactly as ``bench`` does (one torch thread), plans the bench's states
``--reps`` times over and prints the median ms per decision.
"""

from __future__ import annotations

import argparse
import time

import numpy as np
import torch

from difftetris_cli.benchmarking.bench import (
    BenchConfig,
    _build,
    load_bench_critic,
    load_bench_denoiser,
    realistic_states,
)
from difftetris_cli.planning.base import CRITIC_RERANKS


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--denoiser", default="v2")
    ap.add_argument("--K", type=int, default=64)
    ap.add_argument("--H", type=int, default=8)
    ap.add_argument("--rerank", default="heuristic")
    ap.add_argument("--tail", default="survival")
    ap.add_argument("--dqn", default=None)
    ap.add_argument("--futures", type=int, default=1)
    ap.add_argument("--precision", default="fp32")
    ap.add_argument("--states", type=int, default=20)
    ap.add_argument("--reps", type=int, default=10)
    ap.add_argument("--tetris-weights", default=None,
                    help="the tetris evaluation by this shipped name or file (eval "
                         "--tetris-weights): only --rerank score uses it")
    ap.add_argument("--cprofile", action="store_true")
    ap.add_argument("--parts", action="store_true",
                    help="CPU time (time.process_time) per decision and per part")
    a = ap.parse_args()
    torch.set_num_threads(1)
    if a.tetris_weights:
        from difftetris_cli.errors import UserError
        from difftetris_cli.game import expert

        try:
            expert.use_tetris_weights(str(expert.checked_tetris_weights_file(a.tetris_weights)))
        except UserError as exc:
            ap.error(str(exc))
    cfg = BenchConfig(K=a.K, H=a.H, rerank=a.rerank, tail=a.tail, denoiser=a.denoiser,
                      dqn=a.dqn, futures=a.futures)
    if a.precision != "fp32":
        cfg.precision = a.precision
    model, _, arch = load_bench_denoiser(a.denoiser)
    critic = load_bench_critic(a.dqn)[0] if a.rerank in CRITIC_RERANKS else None
    planner = _build(cfg, arch, model, critic)
    planner.prepare()
    states = realistic_states(a.states)
    for i, s in enumerate(states[:2]):
        planner.start_episode(0, i)
        planner.plan(s)

    def loop() -> list[float]:
        out = []
        for _ in range(a.reps):
            for i, s in enumerate(states):
                planner.start_episode(0, i)
                t0 = time.perf_counter()
                planner.plan(s)
                out.append((time.perf_counter() - t0) * 1e3)
        return out

    if a.parts:
        from difftetris_cli.planning.timing import NO_TIMER, StageTimer

        cpu, parts = [], {}
        for _ in range(a.reps):
            for i, s in enumerate(states):
                timer = StageTimer(time.process_time)
                planner.timer = timer
                planner.start_episode(0, i)
                t0 = time.process_time()
                planner.plan(s)
                cpu.append((time.process_time() - t0) * 1e3)
                planner.timer = NO_TIMER
                for k, v in timer.stages.items():
                    parts[k] = parts.get(k, 0.0) + v * 1e3
                parts["other"] = parts.get("other", 0.0) + cpu[-1] - sum(
                    v * 1e3 for v in timer.stages.values())
        n = len(cpu)
        print(f"cpu mean {np.mean(cpu):.2f} ms, median {np.median(cpu):.2f} ms; parts (mean): "
              + ", ".join(f"{k} {v / n:.2f}" for k, v in parts.items()))
        return
    if a.cprofile:
        import cProfile
        import pstats

        prof = cProfile.Profile(time.process_time)
        prof.enable()
        ms = loop()
        prof.disable()
        pstats.Stats(prof).sort_stats("tottime").print_stats(35)
    else:
        ms = loop()
    print(f"median {np.median(ms):.2f} ms over {len(ms)} decisions")


if __name__ == "__main__":
    main()
