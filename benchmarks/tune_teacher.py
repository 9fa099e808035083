"""Tune the ``tetris`` expert evaluation with the cross-entropy method (Szita & Lőrincz 2006).

The search is over the low-stack weight vector (``TETRIS_TERMS``, with ``--surface`` the
surface terms too) and the ``high_stack`` switch; with ``--band``, over a guard band's
weights, its first row and ``high_stack`` (docs/teacher.md), the low-stack evaluation kept
as ``--start`` gives it. Each iteration draws a population of vectors from a diagonal
Gaussian, plays every vector on the same ``--episodes`` short episodes (common random numbers: the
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
GUARD_STACK_RANGE = (8, 17)
"""``--band``: the band's first row; its last is ``high_stack`` - 1, at most 19 (a
``high_stack`` of 20 is never reached: a stack of 20 rows has ended the game)."""
BAND_STD = {"guard_stack": 1.5, "high_stack": 2.0}


def terms(surface: bool, band: bool = False) -> list[str]:
    """The search vector's entries: the ten terms, the surface terms with ``--surface``,
    then ``high_stack``; with ``--band``, the guard band's ten terms and six surface terms
    (``g.`` before each name), ``guard_stack`` and ``high_stack``."""
    if band:
        return ([f"g.{k}" for k in TETRIS_TERMS] + [f"g.{k}" for k in SURFACE_TERMS]
                + ["guard_stack", "high_stack"])
    return list(TETRIS_TERMS) + (list(SURFACE_TERMS) if surface else []) + ["high_stack"]


def term_std(name: str) -> float:
    """The first standard deviation of a searched term (before ``--start-scale``)."""
    return BAND_STD[name] if name == "guard_stack" else START_STD[name.removeprefix("g.")]


def to_vector(d: dict, surface: bool = False, band: bool = False) -> np.ndarray:
    """The search vector of an evaluation ``d``; with ``band``, of its guard band (a file
    without one starts the band at ``high_stack`` with the low-stack weights)."""
    sw = d.get("surface_weights") or {}
    if band:
        g = d.get("guard") or {}
        gw, gs = g.get("weights") or {}, g.get("surface_weights") or {}
        return np.array([float(gw.get(k, d["weights"][k])) for k in TETRIS_TERMS]
                        + [float(gs.get(k, sw.get(k, 0.0))) for k in SURFACE_TERMS]
                        + [g.get("stack", d["high_stack"]), d["high_stack"]], float)
    return np.array([d["weights"][k] for k in TETRIS_TERMS]
                    + ([float(sw.get(k, 0.0)) for k in SURFACE_TERMS] if surface else [])
                    + [d["high_stack"]], float)


def to_params(v: np.ndarray, death: float, expectimax: int,
              base: TetrisParams | None = None) -> TetrisParams:
    """The evaluation of a search vector; with ``base`` (``--band``), ``base``'s low-stack
    evaluation with the vector's guard band and ``high_stack``."""
    n = len(TETRIS_TERMS)
    if base is not None:
        return TetrisParams(base.weights, int(round(v[-1])), base.well_column, death,
                            expectimax, base.surface, guard_stack=int(round(v[-2])),
                            guard_weights=tuple(float(x) for x in v[:n]),
                            guard_surface=tuple(float(x) for x in v[n:-2]))
    return TetrisParams(tuple(float(x) for x in v[:n]), int(round(v[-1])), T.COLS - 1,
                        death, expectimax, tuple(float(x) for x in v[n:-1]))


def clip_high_stack(v: np.ndarray, band: bool = False) -> np.ndarray:
    """The stack switches into their ranges; with ``band``, the band at least one row."""
    v = v.copy()
    if not band:
        v[..., -1] = np.clip(v[..., -1], *HIGH_STACK_RANGE)
        return v
    v[..., -2] = np.clip(v[..., -2], *GUARD_STACK_RANGE)
    v[..., -1] = np.clip(v[..., -1], np.round(v[..., -2]) + 1, T.ROWS)
    return v


def _root_weights(params: list[TetrisParams], owner: np.ndarray, rows: np.ndarray
                  ) -> tuple[np.ndarray, np.ndarray | None]:
    """The per-root ``(weights (G, 10), surface (G, 6) or None)`` of boards ``rows``, each
    read by its game's evaluation ``params[owner]`` (``TetrisParams.root_arrays``: a guard
    band's weights on the roots in it)."""
    weights = np.empty((owner.size, len(TETRIS_TERMS)))
    surface = None
    for j in np.unique(owner):
        sel = owner == j
        w, _, sw = params[j].root_arrays(rows[sel])
        weights[sel] = w
        if sw is not None:
            if surface is None:
                surface = np.zeros((owner.size, len(SURFACE_TERMS)))
            surface[sel] = sw
    return weights, surface


def play_lockstep(params: list[TetrisParams], seeds: list[tuple[int, int]], length: int,
                  expectimax: int) -> dict[str, np.ndarray]:
    """Play every (evaluation, episode) pair for up to ``length`` placements, all boards in
    one batched call per step, each with its evaluation's per-root weights (a guard band's
    on the roots in it, as ``TetrisParams.root_arrays`` gives them). Returns per-game
    score, steps, lines, tetris lines."""
    n_v, n_e = len(params), len(seeds)
    owner = np.repeat(np.arange(n_v), n_e)  # each game's evaluation
    high = np.repeat([p.high_stack for p in params], n_e)
    # each evaluation's own death cost, plus the one `eval` charges
    deaths = np.repeat([p.death + T.DEFAULT_DEATH_PENALTY for p in params], n_e)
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
        w, sw = _root_weights(params, owner[idx], rows[idx])
        sc = tetris_scores_batch(rows[idx], piece[idx], nxt[idx], w, high[idx],
                                 deaths[idx], expectimax_plans=expectimax, surface=sw)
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


def evaluate(pool, params: list[TetrisParams], seeds, length: int, expectimax: int,
             workers: int) -> dict[str, np.ndarray]:
    """``play_lockstep`` with the evaluations split over the pool's workers."""
    parts = np.array_split(np.arange(len(params)), max(1, workers))
    jobs = [([params[i] for i in p], seeds, length, expectimax) for p in parts if p.size]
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
    seeds = [(seed, e) for e in range(episodes)]
    out = {}
    ctx = mp.get_context("fork")
    for n in expectimax:
        t0 = time.time()
        parts = [seeds[i::workers] for i in range(workers) if seeds[i::workers]]
        jobs = [([p], part, max_steps, n) for part in parts]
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
    ap.add_argument("--band", action="store_true",
                    help="search a guard band instead (its ten terms and six surface terms, "
                         "its first row and high_stack), the low-stack evaluation kept as "
                         "--start gives it")
    ap.add_argument("--set", metavar="TERM=VALUE", action="append", default=[],
                    help="start value of one term (any of the searched ones), e.g. holes=-25")
    ap.add_argument("--out", default=str(OUT))
    ap.add_argument("--no-write", action="store_true")
    ap.add_argument("--choose", choices=("compare", "mean", "best"), default="compare",
                    help="the vector written: the better of the final mean and the best "
                         "single vector on fresh games (compare), or either one")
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
        if "guard" in start and not args.band:
            ap.error(f"--start {args.start}: a guard band is tuned with --band")
    if args.band and not args.start:
        ap.error("--band: give the low-stack evaluation with --start")
    base = TetrisParams.from_dict(start) if args.band else None
    names = terms(args.surface, args.band)
    mean = to_vector(start, args.surface, args.band)
    for item in args.set:
        key, _, value = item.partition("=")
        if key not in names:
            ap.error(f"--set {item}: {key!r} is not one of {', '.join(names)}")
        mean[names.index(key)] = float(value)
    if args.band:
        mean = clip_high_stack(mean, band=True)
    std = args.start_scale * np.array([term_std(k) for k in names])
    extra0 = args.noise * std
    n_elite = max(2, int(round(args.elite * args.population)))
    history = []
    best = {"fitness": -np.inf}

    def play(v: np.ndarray) -> TetrisParams:  # a vector as the search's games play it
        return to_params(v, args.death, args.search_expectimax, base)

    ctx = mp.get_context("fork")
    pool = ctx.Pool(args.workers) if args.workers > 1 else None
    try:
        for it in range(args.iterations):
            t0 = time.time()
            pop = clip_high_stack(mean + std * rng.standard_normal((args.population, mean.size)),
                                  args.band)
            pop[0] = mean  # the current mean is always scored too
            seeds = [(args.seed * 1000 + it, e) for e in range(args.episodes)]
            res = evaluate(pool, [play(v) for v in pop], seeds, args.length,
                           args.search_expectimax, args.workers)
            fit = fitness(res, args.length, args.death_cost)
            order = np.argsort(-fit, kind="stable")
            elite = pop[order[:n_elite]]
            extra = extra0 * max(0.0, 1.0 - it / max(1, args.iterations - 1))
            mean = clip_high_stack(elite.mean(axis=0), args.band)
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
        res = evaluate(pool, [play(v) for v in finalists], seeds, args.length,
                       args.search_expectimax, args.workers)
        fit = fitness(res, args.length, args.death_cost)
        pick = {"compare": int(np.argmax(fit)), "mean": 0, "best": 1}[args.choose]
        winner = finalists[pick]
        choice = ("mean", "best")[pick]
    finally:
        if pool is not None:
            pool.close()
            pool.join()
    seconds = time.time() - t_start
    params = to_params(winner, args.death, args.expectimax, base)
    doc = {
        "evaluation": params.to_dict(),
        "optimisation": {
            "method": "cross-entropy method (Szita & Lorincz 2006), diagonal Gaussian",
            "command": "python benchmarks/tune_teacher.py " + " ".join(sys.argv[1:] if argv is None
                                                                       else argv),
            "config": vars(args) | {"out": os.path.relpath(args.out, OUT.parent.parent.parent)},
            "start": start, "terms": names,
            "start_std": {k: term_std(k) for k in names} if args.band else START_STD,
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
