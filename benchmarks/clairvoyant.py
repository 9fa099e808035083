"""Does looking further ahead pay when the future is known? The teacher's search over D
placements told the game's true pieces, paired with players that are not told them.

The question the horizon sections leave (docs/horizon.md): is a longer plan worth nothing
because its pieces are unknown (the imagined ones are right 1 time in 7), or because the
evaluation at its end is wrong about what a board is worth? A player told the true
pieces separates the two. This one plays the teacher's search with every piece of the
plan known: the two-placement plans of the current and next piece (every pair, as the
teacher builds them), the best ``--top`` of them continued over the true pieces after
them, each piece's ``--width`` best placements by the evaluation of the plan one placement
longer, down to the best placement of the last (``score._ply``'s search with the true
piece in place of the mean over the seven). A plan is valued by the evaluation
(``--weights``) of its D placements; a piece with no feasible placement costs the death.
The first action of the best plan is played. D = 2 is the plain two-piece search.

The games are the registry's: the pieces of episode e of seed s are
``engine.episode_rng(s, e)``'s, so each game pairs with ``eval``'s game of that seed and
episode. All games play in lock step, in one batched call a depth per placement.

    .venv/bin/python benchmarks/clairvoyant.py --depth 2 3 4 6 8 --episodes 20 --seed 0 \\
        --db data/horizon.db --against "Search H=4 surface s0 (children_top)"

Each ``--top`` setting is a series of the depths. Each depth after the first is paired
with the one before it in its series, and with every ``--against`` run, game by game
(``analysis.compare.paired_stats``: mean difference, 95% bootstrap CI, Wilcoxon p, wins).
"""

from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import sys
import time
from pathlib import Path

import numpy as np

from difftetris_cli.analysis.compare import paired_stats, resolve_run
from difftetris_cli.analysis.statistics import bootstrap_ci
from difftetris_cli.game import engine as T
from difftetris_cli.game.expert import (
    TetrisParams,
    _group_max,
    _Plans,
    parse_tetris_weights,
    tetris_weights_file,
)
from difftetris_cli.runs.registry import Registry


def piece_sequences(seed: int, episodes: list[int], length: int) -> np.ndarray:
    """The first ``length`` pieces of each episode's game, ``(E, length)``: drawn one at a
    time from ``engine.episode_rng``, as the game draws them."""
    out = np.empty((len(episodes), length), np.int64)
    for j, e in enumerate(episodes):
        rng = T.episode_rng(seed, e)
        out[j] = [rng.integers(T.N_PIECES) for _ in range(length)]
    return out


def _known_ply(plans: _Plans, future: np.ndarray, d: int, width: int, fallback: np.ndarray,
               args: tuple, death: np.ndarray) -> np.ndarray:
    """Each plan's value continued over its root's known pieces ``future[root, d:]``: the
    best placement of piece d by the evaluation of the plan one placement longer, where
    more pieces follow each of its ``width`` best valued so on (``score._ply`` with the
    known piece for the mean over seven). No feasible placement: ``fallback`` minus the
    death cost."""
    piece = future[plans.root, d]
    if d == future.shape[1] - 1:
        best = plans.children_best(piece, *args)
    else:
        parent, sub, v = plans.children_top(piece, width, *args)
        e = v.copy()
        alive = np.flatnonzero(~sub.over)
        if alive.size:
            e[alive] = _known_ply(sub.take(alive), future, d + 1, width, v[alive], args, death)
        best = np.full(plans.root.size, -np.inf)
        np.maximum.at(best, parent, e)
    blocked = ~np.isfinite(best)
    best[blocked] = fallback[blocked] - death[plans.root[blocked]]
    return best


def first_action_values(params: TetrisParams, rows: np.ndarray, piece: np.ndarray,
                        nxt: np.ndarray, future: np.ndarray, top: int, width: int
                        ) -> np.ndarray:
    """Each first action's value on each board, ``(G, 40)``: its best D-placement plan's,
    D = 2 plus the known pieces ``future (G, D - 2)`` after ``nxt``; -inf for infeasible
    first actions and, where plans were searched on, for those outside the ``top``."""
    g_n = rows.shape[0]
    weights, low, surface = params.root_arrays(rows)
    death = np.full(g_n, params.death + T.DEFAULT_DEATH_PENALTY)
    args = (weights, low, params.well_column, death, surface)
    p1 = _Plans.start(rows, piece)
    i1, p2 = p1.children(nxt[p1.root])
    v2 = p2.values(*args)
    ends = np.ones(p1.root.size, bool)  # a first placement with no second: dead on its own
    ends[i1] = False
    p1.over = ends
    v1 = p1.values(*args)
    root = np.concatenate([p2.root, p1.root[ends]])
    first = np.concatenate([p2.first, p1.first[ends]])
    value = np.concatenate([v2, v1[ends]])
    if future.shape[1] and top > 0:
        order = np.lexsort((-value, root))  # each root's plans, best first
        start = np.searchsorted(root[order], np.arange(g_n))
        rank = np.arange(order.size) - start[root[order]]
        keep = order[rank < top]
        keep = keep[keep < p2.root.size]
        keep = keep[~p2.over[keep]]  # dead plans keep their value
        if keep.size:
            value = value.copy()
            value[keep] = _known_ply(p2.take(keep), future, 0, width, value[keep], args,
                                     death)
            # plans outside each root's best ``top`` rank below every searched one
            searched = np.zeros(value.size, bool)
            searched[keep] = True
            has = np.zeros(g_n, bool)
            has[root[keep]] = True
            value = np.where(searched | ~has[root], value, -np.inf)
    best = _group_max(root * T.N_ACTIONS + first, value, g_n * T.N_ACTIONS)
    return best.reshape(g_n, T.N_ACTIONS)


def best_first(values: np.ndarray) -> np.ndarray:
    """The best first action of each row of ``values (G, 40)``, ties to the lower action;
    0 (infeasible: the game ends) where none is finite."""
    finite = np.isfinite(values)
    return np.where(finite.any(axis=1), np.argmax(np.where(finite, values, -np.inf), axis=1),
                    0)


def clairvoyant_actions(params: TetrisParams, rows: np.ndarray, piece: np.ndarray,
                        nxt: np.ndarray, future: np.ndarray, top: int, width: int
                        ) -> np.ndarray:
    """The first action of each board's best D-placement plan, ``(G,)``, D = 2 plus the
    known pieces ``future (G, D - 2)`` after ``nxt``. Boards with no feasible placement get
    action 0 (infeasible: the game ends)."""
    return best_first(first_action_values(params, rows, piece, nxt, future, top, width))


def sampled_values(params: TetrisParams, rows: np.ndarray, piece: np.ndarray,
                   nxt: np.ndarray, futures: np.ndarray, top: int, width: int) -> np.ndarray:
    """``--sampled``: each first action's mean value over each board's M sampled futures
    ``(G, M, D - 2)``, ``(G, 40)``, each future searched as if it were known
    (perfect-information Monte Carlo: the plan after the first action may differ from
    future to future)."""
    g, m = futures.shape[:2]
    v = first_action_values(params, np.repeat(rows, m, axis=0), np.repeat(piece, m),
                            np.repeat(nxt, m), futures.reshape(g * m, -1), top, width)
    return v.reshape(g, m, T.N_ACTIONS).mean(axis=1)


def sampled_actions(params: TetrisParams, rows: np.ndarray, piece: np.ndarray,
                    nxt: np.ndarray, futures: np.ndarray, top: int, width: int) -> np.ndarray:
    """The first action of best ``sampled_values`` on each board, ``(G,)``."""
    return best_first(sampled_values(params, rows, piece, nxt, futures, top, width))


SAMPLED_SALT = 7919
"""``--sampled``'s futures come from ``default_rng([seed, episode, SAMPLED_SALT])``, apart
from the game's pieces."""


def play(params: TetrisParams, seed: int, episodes: list[int], depth: int, cap: int,
         top: int, width: int, sampled: int = 0) -> dict[str, np.ndarray]:
    """Every episode's game to ``cap`` placements by the clairvoyant search of ``depth``
    placements (``sampled`` M > 0: by ``sampled_actions`` over M futures drawn at each
    placement, the true pieces past the next unseen): per-game score, steps, lines,
    tetris lines."""
    seqs = piece_sequences(seed, episodes, cap + depth + 1)
    draws = [np.random.default_rng([seed, e, SAMPLED_SALT]) for e in episodes]
    g = len(episodes)
    rows = np.zeros((g, T.ROWS), np.int32)
    out = {k: np.zeros(g, np.int64) for k in ("score", "steps", "lines", "tetris_lines")}
    alive = np.ones(g, bool)
    for t in range(cap):
        idx = np.flatnonzero(alive)
        if idx.size == 0:
            break
        piece, nxt = seqs[idx, t], seqs[idx, t + 1]
        if sampled:
            futures = np.stack([draws[i].integers(T.N_PIECES, size=(sampled, depth - 2))
                                for i in idx])
            act = sampled_actions(params, rows[idx], piece, nxt, futures, top, width)
        else:
            act = clairvoyant_actions(params, rows[idx], piece, nxt,
                                      seqs[idx, t + 2: t + depth], top, width)
        st = T.play_step(rows[idx], piece, act, nxt)
        rows[idx[st.feasible]] = st.rows[st.feasible]
        out["score"][idx] += st.points
        out["lines"][idx] += st.lines
        out["tetris_lines"][idx] += np.where(st.lines == 4, 4, 0)
        out["steps"][idx] += st.feasible
        alive[idx] = st.feasible & ~st.game_over
    return out


def draw(curves, drawn, args, path: Path) -> None:
    """Score (mean, 95% bootstrap CI) and tetris share against depth: the clairvoyant
    search as a line per ``--top``, the ``--against`` runs drawn at their depth as points
    (the players that do not know the pieces past the next)."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(10, 4.2), dpi=120)
    FigureCanvasAgg(fig)
    ax, bx = fig.subplots(1, 2)

    def bars(scores):
        lo, hi = bootstrap_ci(scores)
        return scores.mean(), [[scores.mean() - lo], [hi - scores.mean()]]

    blues = ("#1f77b4", "#17becf", "#7f7f7f", "#bcbd22")
    d = sorted({c[0] for _, curve in curves for c in curve})
    for j, (top, curve) in enumerate(curves):
        x = [c[0] for c in curve]
        means = [bars(c[1]) for c in curve]
        colour = blues[j % len(blues)]
        ax.errorbar(x, [m for m, _ in means], yerr=np.hstack([e for _, e in means]),
                    marker="o", capsize=3, color=colour,
                    label=f"told the true pieces, {top} best pairs searched on")
        bx.plot(x, [100 * c[2] for c in curve], marker="o", color=colour)
    others = ("#ff7f0e", "#2ca02c", "#d62728", "#9467bd", "#8c564b", "#e377c2")
    for i, (at, label, scores, share) in enumerate(drawn):
        m, e = bars(scores)
        colour = others[i % len(others)]
        ax.errorbar([at], [m], yerr=e, marker="s", capsize=3, linestyle="none",
                    color=colour, label=label)
        bx.plot([at], [100 * share], marker="s", linestyle="none", color=colour)
    ax.set_xlabel("placements planned (D, or the run's H)")
    ax.set_ylabel(f"mean score at the {args.cap} cap (95% CI)")
    bx.set_xlabel("placements planned (D, or the run's H)")
    bx.set_ylabel("share of lines cleared by tetrises (%)")
    for a in (ax, bx):
        a.set_xticks(sorted({*d, *(x[0] for x in drawn)}))
        a.grid(alpha=0.3)
    ax.legend(fontsize=7, loc="lower right")
    fig.suptitle(f"The teacher's search ({args.weights}) with the future known, seed "
                 f"{args.seed}, {args.episodes} games a point", fontsize=10)
    fig.tight_layout()
    fig.savefig(path)


def _worker(a):
    return play(*a)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--depth", type=int, nargs="+", default=[2, 3, 4])
    ap.add_argument("--episodes", type=int, default=20)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--cap", type=int, default=2000)
    ap.add_argument("--weights", default="surface",
                    help="the evaluation: a shipped name or a weights file")
    ap.add_argument("--top", type=int, nargs="+", default=None,
                    help="two-placement plans searched on, one curve each (default: the "
                         "file's expectimax_plans)")
    ap.add_argument("--width", type=int, default=2,
                    help="placements a known piece keeps for the next (not the last)")
    ap.add_argument("--sampled", type=int, default=0, metavar="M",
                    help="not told the pieces: M futures sampled at each placement, each "
                         "searched as if known, first actions by their mean (0: told)")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--db", help="a registry holding the --against runs")
    ap.add_argument("--against", action="append", default=[],
                    help="a run (label or id) of the same seed to pair each depth's games "
                         "with, episode by episode; LABEL@D also draws it in --figure at "
                         "depth D (the placements its plans value), LABEL@D:NAME as NAME "
                         "(repeatable)")
    ap.add_argument("--figure", help="a PNG of score and tetris share against depth")
    args = ap.parse_args(argv)
    against, drawn = {}, []
    if args.against:
        with Registry(args.db, create=False) as registry:
            for given in args.against:
                label, _, at = given.rpartition("@")
                at, _, name = at.partition(":")
                if not (label and at.isdigit()):
                    label, at, name = given, "", ""
                run_id = resolve_run(registry, label)["run_id"]
                against[label] = {r["episode"]: r["score"] for r in registry.db.query(
                    "SELECT episode, score FROM episodes WHERE run_id = ?", [run_id])}
                if at:
                    share = registry.db.execute(
                        "SELECT SUM(CASE WHEN lines = 4 THEN 4 ELSE 0 END) * 1.0 / SUM(lines) "
                        "FROM decisions WHERE run_id = ?", [run_id]).fetchone()[0]
                    drawn.append((int(at), name or label,
                                  np.array(list(against[label].values()), float), float(share)))
    curves = []
    params = parse_tetris_weights(Path(tetris_weights_file(args.weights)).read_text())
    tops = [params.expectimax_plans] if args.top is None else args.top
    eps = list(range(args.episodes))
    parts = [eps[i::args.workers] for i in range(args.workers) if eps[i::args.workers]]
    ctx = mp.get_context("fork")
    with ctx.Pool(len(parts)) as pool:
        for top in tops:
            previous, curve = None, []
            for depth in args.depth:
                t0 = time.perf_counter()
                res = pool.map(_worker, [(params, args.seed, p, depth, args.cap, top,
                                          args.width, args.sampled) for p in parts])
                seconds = time.perf_counter() - t0
                cat = {k: np.zeros(len(eps), np.int64) for k in res[0]}
                for p, r in zip(parts, res, strict=True):
                    for k, v in r.items():
                        cat[k][p] = v
                share = float(cat["tetris_lines"].sum()) / max(1, int(cat["lines"].sum()))
                print(json.dumps({
                    "depth": depth, "top": top, "width": args.width, "sampled": args.sampled,
                    "weights": args.weights,
                    "seed": args.seed, "episodes": len(eps), "cap": args.cap,
                    "mean_score": round(float(cat["score"].mean()), 2),
                    "share_at_cap": round(float((cat["steps"] >= args.cap).mean()), 3),
                    "tetris_share": round(share, 4),
                    "points_per_line": round(float(cat["score"].sum())
                                             / max(1, int(cat["lines"].sum())), 2),
                    "scores": cat["score"].tolist(), "seconds": round(seconds, 1)}), flush=True)
                pairs = [(f"depth {previous[0]}", previous[1])] if previous else []
                pairs += [(label, np.array([by[e] for e in eps], float))
                          for label, by in against.items()]
                for name, other in pairs:
                    st = paired_stats(cat["score"], other)
                    print(json.dumps({"depth": depth, "top": top, "against": name,
                                      **{k: round(v, 3) if isinstance(v, float) else v
                                         for k, v in st.items()}}), flush=True)
                previous = (depth, cat["score"].astype(float))
                curve.append((depth, cat["score"].astype(float), share))
            curves.append((top, curve))
    if args.figure:
        draw(curves, drawn, args, Path(args.figure))
    return 0


if __name__ == "__main__":
    sys.exit(main())
