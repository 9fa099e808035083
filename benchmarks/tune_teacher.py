"""Tune the ``tetris`` expert evaluation with the cross-entropy method (Szita & Lőrincz 2006).

The search is over the low-stack weight vector (``TETRIS_TERMS``) and the ``high_stack``
switch. Each iteration draws a population of vectors from a diagonal Gaussian, plays
every vector on the same ``--episodes`` short episodes (common random numbers: the
episodes change from one iteration to the next, not between vectors), keeps the best
``--elite`` fraction by fitness and refits the mean and standard deviation to them (plus
a decaying noise term, as in Szita & Lőrincz, so the search does not collapse early).

Fitness of a vector: points per placement over its episodes, where a game that dies
before ``--length`` placements scores nothing more (so death costs the points it would
have made), minus ``--death-cost`` points per placement per died game share.

All games of an iteration run in lock step on the batched engine
(``expert.tetris_scores_batch`` takes one weight vector per board), split over
``--workers`` processes. The search plays the plain two-piece search; the winner is
validated at the cap with the shipped search (``expectimax_plans``). The result, with
the config and the history, is written to ``difftetris_cli/game/tetris_weights.json``.

    .venv/bin/python benchmarks/tune_teacher.py --seed 0 --population 24 --iterations 10 \\
        --episodes 4 --length 400 --workers 2
"""

from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import os
import sys
import time
from pathlib import Path

import numpy as np

from difftetris_cli.game import engine as T
from difftetris_cli.game.expert import (
    SURFACE_TERMS,
    TETRIS_TERMS,
    TetrisParams,
    tetris_scores_batch,
)
from difftetris_cli.game.seeds import TEACHER_TUNING

OUT = Path(__file__).resolve().parent.parent / "difftetris_cli" / "game" / "tetris_weights.json"

START = {
    "weights": {
        "landing_height": -4.5, "eroded_cells": 0.0, "row_transitions": -3.2,
        "col_transitions": -9.3, "holes": -7.9, "wells": -3.4, "points": 3.0,
        "well_cells": -20.0, "small_clear": -60.0, "max_height": 0.0,
    },
    "high_stack": 15,
}
"""Hand-set start: El-Tetris' weights on the board with the well counted as filled (its
eroded-cells reward dropped, it pays for every clear), tetrises paid, small clears and
blocks in the well penalised."""
START_STD = {
    "landing_height": 1.5, "eroded_cells": 1.5, "row_transitions": 1.0,
    "col_transitions": 3.0, "holes": 3.0, "wells": 1.0, "points": 1.5,
    "well_cells": 8.0, "small_clear": 25.0, "max_height": 2.0, "high_stack": 2.0,
    "misfits": 4.0, "bumpiness": 0.5, "height_excess_sq": 0.3, "well_garbage": 8.0,
    "ready_deficit": 5.0, "ready_rows": 4.0,
}
HIGH_STACK_RANGE = (8, 18)


def terms(surface: bool) -> list[str]:
    """The search vector's entries: the ten terms, the surface terms with ``--surface``,
    then ``high_stack``."""
    return list(TETRIS_TERMS) + (list(SURFACE_TERMS) if surface else []) + ["high_stack"]


def to_vector(d: dict, surface: bool = False) -> np.ndarray:
    sw = d.get("surface_weights") or {}
    return np.array([d["weights"][k] for k in TETRIS_TERMS]
                    + ([float(sw.get(k, 0.0)) for k in SURFACE_TERMS] if surface else [])
                    + [d["high_stack"]], float)


def to_params(v: np.ndarray, death: float, expectimax: int) -> TetrisParams:
    n = len(TETRIS_TERMS)
    return TetrisParams(tuple(float(x) for x in v[:n]), int(round(v[-1])), T.COLS - 1,
                        death, expectimax, tuple(float(x) for x in v[n:-1]))


def clip_high_stack(v: np.ndarray) -> np.ndarray:
    v = v.copy()
    v[..., -1] = np.clip(v[..., -1], *HIGH_STACK_RANGE)
    return v


def play_lockstep(vectors: np.ndarray, seeds: list[tuple[int, int]], length: int,
                  death: float, expectimax: int) -> dict[str, np.ndarray]:
    """Play every (vector, episode) pair for up to ``length`` placements, all boards in
    one batched call per step. Returns per-game score, steps, lines, tetris lines."""
    n_v, n_e = len(vectors), len(seeds)
    vec = np.repeat(vectors, n_e, axis=0)
    n = len(TETRIS_TERMS)
    weights = vec[:, :n]
    surface = vec[:, n:-1] if vec.shape[1] > n + 1 else None
    high = np.round(vec[:, -1]).astype(np.int64)
    deaths = np.full(len(vec), death + T.DEFAULT_DEATH_PENALTY)  # as `eval` charges it
    rngs = [T.episode_rng(s, e) for _ in range(n_v) for s, e in seeds]
    g = len(rngs)
    rows = np.zeros((g, T.ROWS), np.int32)
    piece = np.array([r.integers(T.N_PIECES) for r in rngs])
    nxt = np.array([r.integers(T.N_PIECES) for r in rngs])
    score = np.zeros(g, np.int64)
    steps = np.zeros(g, np.int64)
    lines = np.zeros(g, np.int64)
    tetris_lines = np.zeros(g, np.int64)
    alive = np.ones(g, bool)
    for _ in range(length):
        idx = np.flatnonzero(alive)
        if idx.size == 0:
            break
        sc = tetris_scores_batch(rows[idx], piece[idx], nxt[idx], weights[idx], high[idx],
                                 deaths[idx], expectimax_plans=expectimax,
                                 surface=None if surface is None else surface[idx])
        act = np.argmax(sc, axis=1)
        st = T.play_step(rows[idx], piece[idx], act, nxt[idx])
        ok = st.feasible
        rows[idx[ok]] = st.rows[ok]
        score[idx] += st.points
        lines[idx] += st.lines
        tetris_lines[idx] += np.where(st.lines == 4, 4, 0)
        steps[idx] += ok
        alive[idx] = ok & ~st.game_over
        piece[idx] = nxt[idx]
        nxt[idx] = [rngs[i].integers(T.N_PIECES) for i in idx]
    return {"score": score.reshape(n_v, n_e), "steps": steps.reshape(n_v, n_e),
            "lines": lines.reshape(n_v, n_e), "tetris_lines": tetris_lines.reshape(n_v, n_e)}


def _worker(args):
    return play_lockstep(*args)


def evaluate(pool, vectors: np.ndarray, seeds, length: int, death: float, expectimax: int,
             workers: int) -> dict[str, np.ndarray]:
    """``play_lockstep`` with the vectors split over the pool's workers."""
    parts = np.array_split(np.arange(len(vectors)), max(1, workers))
    jobs = [(vectors[p], seeds, length, death, expectimax) for p in parts if p.size]
    results = pool.map(_worker, jobs) if pool is not None else [_worker(j) for j in jobs]
    return {k: np.concatenate([r[k] for r in results]) for k in results[0]}


def fitness(res: dict[str, np.ndarray], length: int, death_cost: float) -> np.ndarray:
    died = res["steps"] < length
    return res["score"].sum(axis=1) / (length * res["score"].shape[1]) - death_cost * died.mean(1)


def validate(path: str, episodes: int, seed: int, max_steps: int, expectimax: list[int],
             workers: int) -> dict:
    """Play the weights of ``path`` at the cap on episodes ``0 .. episodes-1`` of ``seed``
    (the episodes of ``difftetris eval --seed SEED``: the same pieces, the same decisions)
    for each expectimax setting, and store the figures under ``validation`` in the file."""
    doc = json.loads(Path(path).read_text())
    p = TetrisParams.from_dict(doc["evaluation"])
    if p.guard_stack:
        raise SystemExit(f"{path}: a guard band is not played by the lock-step validation; "
                         "validate it with difftetris eval --tetris-weights")
    vec = np.array([[*p.weights, *p.surface, p.high_stack]])
    seeds = [(seed, e) for e in range(episodes)]
    out = {}
    ctx = mp.get_context("fork")
    for n in expectimax:
        t0 = time.time()
        parts = [seeds[i::workers] for i in range(workers) if seeds[i::workers]]
        jobs = [(vec, part, max_steps, p.death, n) for part in parts]
        with ctx.Pool(len(jobs)) as pool:
            res = pool.map(_worker, jobs)
        order = [e for part in parts for e in part]
        cat = {k: np.concatenate([r[k][0] for r in res]) for k in res[0]}
        idx = np.argsort([e for _, e in order])
        cat = {k: v[idx] for k, v in cat.items()}
        seconds = time.time() - t0
        row = {
            "expectimax_plans": n, "episodes": episodes, "seed": seed, "max_steps": max_steps,
            "mean_score": float(cat["score"].mean()),
            "share_at_cap": float((cat["steps"] == max_steps).mean()),
            "points_per_line": float(cat["score"].sum() / max(1, cat["lines"].sum())),
            "tetris_share": float(cat["tetris_lines"].sum() / max(1, cat["lines"].sum())),
            "scores": cat["score"].tolist(), "steps": cat["steps"].tolist(),
            "seconds": round(seconds, 1),
            "cpu_ms_per_decision_batched": round(1e3 * seconds * workers / cat["steps"].sum(), 2),
        }
        out[str(n)] = row
        print(json.dumps({k: v for k, v in row.items() if k not in ("scores", "steps")}),
              flush=True)
    doc.setdefault("validation", {}).update(out)
    Path(path).write_text(json.dumps(doc, indent=1) + "\n")
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--population", type=int, default=24)
    ap.add_argument("--elite", type=float, default=0.25, help="elite fraction")
    ap.add_argument("--iterations", type=int, default=10)
    ap.add_argument("--episodes", type=int, default=4, help="episodes per vector per iteration")
    ap.add_argument("--length", type=int, default=400, help="placements per search episode")
    ap.add_argument("--noise", type=float, default=0.5,
                    help="extra std added at iteration 0 (as a fraction of the start std), "
                         "decaying linearly to 0")
    ap.add_argument("--death", type=float, default=1.0e4,
                    help="the evaluation's own death cost (added to --death-penalty)")
    ap.add_argument("--death-cost", type=float, default=3.0,
                    help="fitness cost of a death, points per placement")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--expectimax", type=int, default=16,
                    help="expectimax plans of the shipped search")
    ap.add_argument("--search-expectimax", type=int, default=0,
                    help="expectimax plans of the search's own games (0: the two-piece search)")
    ap.add_argument("--start", metavar="JSON", default=None,
                    help="start from this weights file's evaluation (default: the hand-set "
                         "START), with --start-scale x START_STD as the first std")
    ap.add_argument("--start-scale", type=float, default=1.0)
    ap.add_argument("--surface", action="store_true",
                    help="search the surface terms (expert.SURFACE_TERMS) too")
    ap.add_argument("--set", metavar="TERM=VALUE", action="append", default=[],
                    help="start value of one term (any of the searched ones), e.g. holes=-25")
    ap.add_argument("--out", default=str(OUT))
    ap.add_argument("--no-write", action="store_true")
    ap.add_argument("--validate", metavar="JSON",
                    help="only validate the weights file JSON at the cap (see --val-*)")
    ap.add_argument("--val-episodes", type=int, default=20)
    ap.add_argument("--val-seed", type=int, default=0)
    ap.add_argument("--val-max-steps", type=int, default=2000)
    ap.add_argument("--val-expectimax", type=int, nargs="+", default=[0],
                    help="expectimax_plans settings to validate")
    args = ap.parse_args(argv)
    if args.validate:
        validate(args.validate, args.val_episodes, args.val_seed, args.val_max_steps,
                 args.val_expectimax, args.workers)
        return 0

    t_start = time.time()
    rng = np.random.default_rng([args.seed, TEACHER_TUNING])
    start = START
    if args.start:
        start = json.loads(Path(args.start).read_text())["evaluation"]
        if "guard" in start:
            ap.error(f"--start {args.start}: the search does not tune a guard band")
    names = terms(args.surface)
    mean = to_vector(start, args.surface)
    for item in args.set:
        key, _, value = item.partition("=")
        if key not in names:
            ap.error(f"--set {item}: {key!r} is not one of {', '.join(names)}")
        mean[names.index(key)] = float(value)
    std = args.start_scale * np.array([START_STD[k] for k in names])
    extra0 = args.noise * std
    n_elite = max(2, int(round(args.elite * args.population)))
    history = []
    best = {"fitness": -np.inf}
    ctx = mp.get_context("fork")
    pool = ctx.Pool(args.workers) if args.workers > 1 else None
    try:
        for it in range(args.iterations):
            t0 = time.time()
            pop = clip_high_stack(mean + std * rng.standard_normal((args.population, mean.size)))
            pop[0] = mean  # the current mean is always scored too
            seeds = [(args.seed * 1000 + it, e) for e in range(args.episodes)]
            res = evaluate(pool, pop, seeds, args.length, args.death, args.search_expectimax,
                           args.workers)
            fit = fitness(res, args.length, args.death_cost)
            order = np.argsort(-fit, kind="stable")
            elite = pop[order[:n_elite]]
            extra = extra0 * max(0.0, 1.0 - it / max(1, args.iterations - 1))
            mean = clip_high_stack(elite.mean(axis=0))
            std = np.sqrt(elite.var(axis=0) + extra ** 2)
            if fit[order[0]] > best["fitness"]:
                best = {"fitness": float(fit[order[0]]), "iteration": it,
                        "vector": pop[order[0]].tolist()}
            row = {
                "iteration": it, "seconds": round(time.time() - t0, 1),
                "fitness_best": float(fit[order[0]]), "fitness_mean_vector": float(fit[0]),
                "fitness_elite": float(fit[order[:n_elite]].mean()),
                "fitness_population": float(fit.mean()),
                "died_share": float((res["steps"] < args.length).mean()),
                "mean": mean.tolist(), "std": std.tolist(),
            }
            history.append(row)
            print(json.dumps({k: row[k] for k in row if k not in ("mean", "std")}), flush=True)
        # the final mean against the best single vector, on fresh episodes, same search
        finalists = np.stack([mean, np.array(best["vector"])])
        seeds = [(args.seed * 1000 + 999, e) for e in range(2 * args.episodes)]
        res = evaluate(pool, finalists, seeds, args.length, args.death, args.search_expectimax,
                       args.workers)
        fit = fitness(res, args.length, args.death_cost)
        winner = finalists[int(np.argmax(fit))]
        choice = "mean" if int(np.argmax(fit)) == 0 else "best"
    finally:
        if pool is not None:
            pool.close()
            pool.join()
    seconds = time.time() - t_start
    params = to_params(winner, args.death, args.expectimax)
    doc = {
        "evaluation": params.to_dict(),
        "optimisation": {
            "method": "cross-entropy method (Szita & Lorincz 2006), diagonal Gaussian",
            "command": "python benchmarks/tune_teacher.py " + " ".join(sys.argv[1:] if argv is None
                                                                       else argv),
            "config": vars(args) | {"out": os.path.relpath(args.out, OUT.parent.parent.parent)},
            "start": start, "start_std": START_STD, "terms": names,
            "final": {"chosen": choice, "fitness_mean": float(fit[0]),
                      "fitness_best": float(fit[1])},
            "seconds": round(seconds, 1), "cpu_count": os.cpu_count(),
            "history": history,
        },
    }
    print(json.dumps({"chosen": choice, "fitness": fit.tolist(), "seconds": round(seconds, 1),
                      "evaluation": params.to_dict()}), flush=True)
    if not args.no_write:
        Path(args.out).write_text(json.dumps(doc, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
