"""Time causal planners side by side in one process: this tree, an older snapshot of the
package (``--base DIR``, e.g. ``git archive`` of the parent commit) and this tree in bf16.

Every bench state is planned by each planner in turn (the order rotates, so load drift
hits all alike); ``--vs 'OPTIONS'`` adds another configuration of this tree (e.g. v2
beside the score planner); the medians of wall and CPU time (``time.process_time``) and their
ratios to the first planner are printed as one JSON line. One torch thread.

    .venv/bin/python benchmarks/causal_ab.py --base /tmp/dt_base --denoiser v2 --K 64 --H 8

With ``--base``, both trees' kernels are compiled in this process into a fresh numba
cache folder: caches that two other processes wrote can give two different kernels one
symbol name, and then one tree runs the other's (``_own_kernel_cache``; docs/speed.md).
"""

from __future__ import annotations

import argparse
import contextlib
import json
import shlex
import sys
import time
from pathlib import Path

import numpy as np
import torch


class Package:
    """One copy of the package (``path``: a snapshot; None: this tree) in this process.

    Its modules live in ``mods`` under their real names and are put back into
    ``sys.modules`` (and the snapshot onto ``sys.path``) by ``active()`` whenever its
    planners are built or run: the package imports some modules lazily (an architecture's
    model and planner, at build time), and such an import must find that copy's modules,
    never the other's."""

    def __init__(self, path: str | None):
        self.path, self.mods = path, {}
        with self.active():
            import difftetris_cli.benchmarking.bench as bench
        if path is not None:
            assert bench.__file__.startswith(path), bench.__file__
        self.bench = bench

    @contextlib.contextmanager
    def active(self):
        others = {k: sys.modules.pop(k) for k in [k for k in sys.modules
                                                  if k.startswith("difftetris_cli")]}
        sys.modules.update(self.mods)
        if self.path is not None:
            sys.path.insert(0, self.path)
        try:
            yield
        finally:
            if self.path is not None:
                sys.path.remove(self.path)
            self.mods = {k: sys.modules.pop(k) for k in [k for k in sys.modules
                                                         if k.startswith("difftetris_cli")]}
            sys.modules.update(others)


def _use_tetris_weights(pkg: Package, name: str | None) -> None:
    """``--tetris-weights`` as the evaluation of ``pkg``, process-wide as eval sets it:
    that package's planners all read it."""
    if name:
        with pkg.active():
            from difftetris_cli.game import expert
            expert.use_tetris_weights(expert.tetris_weights_file(name))


def build(pkg: Package, a, precision: str):
    with pkg.active():
        planner, states = _build(pkg.bench, a, precision)
        where = sys.modules[type(planner).__module__].__file__
    if pkg.path is not None:  # the planner is the snapshot's own, lazy imports included
        assert where.startswith(pkg.path), where
    return pkg, planner, states


def _build(bench, a, precision: str):
    cfg = bench.BenchConfig(K=a.K, H=a.H, rerank=a.rerank, tail=a.tail, denoiser=a.denoiser,
                            dqn=a.dqn, futures=a.futures)
    if precision != "fp32":
        cfg.precision = precision
    cfg.compile = a.compile
    model, _, arch = bench.load_bench_denoiser(a.denoiser)
    critic = bench.load_bench_critic(a.dqn)[0] if a.rerank in ("dqn", "hybrid", "mpc") else None
    return bench._build(cfg, arch, model, critic), bench.realistic_states(a.states)


def _own_kernel_cache() -> None:
    """Compile both trees' numba kernels in this process, into a fresh cache folder.

    A kernel's machine-code symbol is its module's name and a counter of the process that
    compiled it. Two trees' caches written by two processes can then hold one symbol name
    each for two different functions, and once both are loaded here one tree's kernels
    call the other's: where the two differ, a wrong result or a stop inside a kernel
    (``NRT_adapt_ndarray_to_python``: ``'descr' is NULL``). Compiled here, every symbol
    is this process's own (a few seconds a tree)."""
    import os
    import tempfile

    os.environ["NUMBA_CACHE_DIR"] = tempfile.mkdtemp(prefix="causal_ab_numba_")
    if "numba" in sys.modules:
        from numba.core import config

        config.reload_config()


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--base", default=None)
    ap.add_argument("--bf16", action="store_true")
    ap.add_argument("--denoiser", default="v2")
    ap.add_argument("--K", type=int, default=64)
    ap.add_argument("--H", type=int, default=8)
    ap.add_argument("--rerank", default="heuristic")
    ap.add_argument("--tail", default="survival")
    ap.add_argument("--dqn", default=None)
    ap.add_argument("--futures", type=int, default=1)
    ap.add_argument("--compile", action="store_true",
                    help="torch.compile the decode steps (eval --compile)")
    ap.add_argument("--states", type=int, default=30)
    ap.add_argument("--reps", type=int, default=1)
    ap.add_argument("--tetris-weights", default=None,
                    help="this tree's tetris evaluation for the whole process (a shipped name "
                         "or a file, as eval --tetris-weights): only --rerank score uses it")
    ap.add_argument("--vs", default=None,
                    help="another configuration of this tree, interleaved with it, e.g. "
                         "'--denoiser v2 --rerank heuristic' (options it does not name are "
                         "this run's)")
    a = ap.parse_args()
    torch.set_num_threads(1)
    planners = {}
    if a.base:
        _own_kernel_cache()
        base = Package(a.base)
        _use_tetris_weights(base, a.tetris_weights)
        planners["base"] = build(base, a, "fp32")
    mine = Package(None)
    _use_tetris_weights(mine, a.tetris_weights)
    planners["this"] = build(mine, a, "fp32")
    if a.bf16:
        planners["this_bf16"] = build(mine, a, "bf16")
    if a.vs:  # the later options win
        planners["vs"] = build(mine, ap.parse_args(sys.argv[1:] + shlex.split(a.vs)), "fp32")
    wall = {k: [] for k in planners}
    cpu = {k: [] for k in planners}
    actions = {k: [] for k in planners}
    names = list(planners)
    for name in names:  # warm-up
        pkg, p, states = planners[name]
        with pkg.active():
            for i in range(2):
                p.start_episode(0, i)
                p.plan(states[i])
    for r in range(a.reps):
        for i in range(a.states):
            order = names[(i + r) % len(names):] + names[:(i + r) % len(names)]
            for name in order:
                pkg, p, states = planners[name]
                with pkg.active():  # outside the timed call
                    p.start_episode(0, i)
                    c0, t0 = time.process_time(), time.perf_counter()
                    d = p.plan(states[i])
                    wall[name].append((time.perf_counter() - t0) * 1e3)
                    cpu[name].append((time.process_time() - c0) * 1e3)
                if r == 0:
                    actions[name].append((d.action, d.chosen))
    first = names[0]
    out = {"config": vars(a), "sources": {k: str(Path(v[0].bench.__file__).parents[2])
                                          for k, v in planners.items()},
           "cpu": mine.bench.cpu_fields()["cpu_label"]}
    for name in names:
        out[name] = {"wall_ms": round(float(np.median(wall[name])), 3),
                     "cpu_ms": round(float(np.median(cpu[name])), 3),
                     "wall_ratio": round(float(np.median(wall[name]) / np.median(wall[first])), 3),
                     "cpu_ratio": round(float(np.median(cpu[name]) / np.median(cpu[first])), 3),
                     "same_decisions_as_first": actions[name] == actions[first]}
    print(json.dumps(out))


if __name__ == "__main__":
    main()
