"""A value of the future in the game's points, fitted on rollouts of the teacher: one step
of approximate policy iteration, written as a ``--tetris-weights`` file.

The teacher's evaluation adds hand-set board terms to the points of its plan. This script
asks what those board terms are worth in points. It samples boards from recorded games
(``--label``, any runs of a registry), moves each on by 0 to ``--perturb`` placements of
random pieces, chosen at random among the teacher's ``--top`` best (so that the boards a
search looks at, not only those a game keeps, are in the sample), and plays each board on
by the teacher (``--weights``, ``--expectimax`` plans continued over the third piece) for
``--length`` placements over ``--futures`` random piece sequences. A board's return is the
points those placements make, minus ``--death`` points where the game ends within them
(a death forfeits the rest of the game, about the mean rate times the placements left).

The value is the least-squares fit of the return on the evaluation's twelve board terms
(the six of ``expert.tetris_board_features`` and the six surface terms) and a constant.
It is then written as an evaluation: the plan's points at weight 1, no per-placement
terms (landing height, eroded cells, small clears), the fitted board terms, the same
survival mode (``high_stack``) and search (``expectimax_plans``) as ``--weights``. The
teacher then plays the plan whose points plus fitted value at its end are best: the
greedy policy of the teacher's own value, in points. Held-out boards give the fit's error
against the mean of their futures, beside the error of that mean itself (the spread of
the futures over their number), so the part of the error no value of the board can
remove is shown apart from the part a better value could.

    .venv/bin/python benchmarks/fitted_value.py --db data/horizon.db \\
        --label "Search (H=4), surface, seed 1, 20 episodes" --boards 4000 --futures 4 \\
        --length 100 --workers 2 --out /tmp/fitted.json
"""

from __future__ import annotations

import argparse
import hashlib
import json
import multiprocessing as mp
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from decision_oracle import load, play_on, teacher_scores  # noqa: E402

from difftetris_cli.analysis.compare import resolve_run  # noqa: E402
from difftetris_cli.game import engine as T  # noqa: E402
from difftetris_cli.game import kernels as K  # noqa: E402
from difftetris_cli.game.expert import (  # noqa: E402
    SURFACE_TERMS,
    TETRIS_TERMS,
    TetrisParams,
    parse_tetris_weights,
    placement_parts,
    tetris_board_features,
    tetris_weights_file,
)
from difftetris_cli.runs.registry import Registry  # noqa: E402

BOARD_TERMS = ("row_transitions", "col_transitions", "holes", "wells", "well_cells",
               "max_height")
"""``expert.tetris_board_features``' columns, in its order."""
FEATURES = BOARD_TERMS + SURFACE_TERMS
PLACEMENT_TERMS = ("landing_height", "eroded_cells", "points", "small_clear")
"""A placement's own terms: its landing height, eroded cells, points and whether it cleared
1-3 lines (the evaluation's per-placement terms)."""


def features(rows: np.ndarray, well_column: int) -> np.ndarray:
    """The twelve board terms of each board, ``(B, 12)`` float64 (``FEATURES`` order)."""
    rows = np.asarray(rows)
    return np.column_stack([tetris_board_features(rows, well_column),
                            K.surface_features(rows, int(well_column)).astype(np.float64)])


def perturb(params: TetrisParams, rows: np.ndarray, steps: np.ndarray, top: int,
            rng: np.random.Generator) -> np.ndarray:
    """Each board moved on by ``steps[b]`` placements of uniform random pieces, each placement
    drawn uniformly among the teacher's ``top`` best for that piece (a placement that would
    end the game is not taken: the board stays as it is)."""
    rows = rows.copy()
    for k in range(int(steps.max(initial=0))):
        idx = np.flatnonzero(steps > k)
        piece = rng.integers(T.N_PIECES, size=idx.size)
        nxt = rng.integers(T.N_PIECES, size=idx.size)
        sc = teacher_scores(params, rows[idx], piece, nxt, 0)
        order = np.argsort(-sc, axis=1, kind="stable")[:, :top]
        n_ok = np.isfinite(np.take_along_axis(sc, order, axis=1)).sum(axis=1)
        pick = (rng.random(idx.size) * np.maximum(n_ok, 1)).astype(np.int64)
        act = order[np.arange(idx.size), pick]
        ok = n_ok > 0
        after, _, over = T.place_rows(rows[idx[ok]], piece[ok], act[ok])[:3]
        keep = ~over
        rows[idx[ok][keep]] = after[keep]
    return rows


def siblings(params: TetrisParams, rows: np.ndarray, n_sib: int, top: int,
             rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Sibling boards: on each board one uniform random piece is placed ``n_sib`` ways,
    drawn without repeats among the teacher's ``top`` best placements of it (placements
    that end the game left out). Returns ``(group (S,), boards (S, 20), placement (S, 4))``:
    the index of the board each sibling grew from, the sibling, and its placement's own
    terms (``PLACEMENT_TERMS``)."""
    b_n = rows.shape[0]
    piece = rng.integers(T.N_PIECES, size=b_n)
    nxt = rng.integers(T.N_PIECES, size=b_n)
    sc = teacher_scores(params, rows, piece, nxt, 0)
    order = np.argsort(-sc, axis=1, kind="stable")[:, :top]
    ok = np.isfinite(np.take_along_axis(sc, order, axis=1))
    # a random order of each board's feasible top placements, the first n_sib kept
    key = np.where(ok, rng.random(ok.shape), 2.0)
    pick = np.argsort(key, axis=1, kind="stable")[:, :n_sib]
    chosen = np.take_along_axis(order, pick, axis=1)
    valid = np.take_along_axis(ok, pick, axis=1)
    g, j = np.nonzero(valid)
    after, lines, over, landing, eroded = placement_parts(rows[g], piece[g], chosen[g, j])
    terms = np.column_stack([landing, eroded, T.POINTS[lines],
                             (lines > 0) & (lines < 4)]).astype(np.float64)
    return g[~over], after[~over], terms[~over]


def returns(params: TetrisParams, rows: np.ndarray, n_futures: int, length: int,
            expectimax: int, death: float, seed: int, keys: np.ndarray) -> np.ndarray:
    """The return of each board over each future, ``(B, F)``: the points of ``length``
    placements played on by the teacher, minus ``death`` where the game ended. Future ``m``
    of board ``b`` is drawn from ``(seed, keys[b], m)`` alone, so boards of one key (the
    siblings of a group) meet the same futures."""
    b_n = rows.shape[0]
    seqs = np.stack([[np.random.default_rng([seed, int(keys[b]), m]).integers(
        T.N_PIECES, size=length + 1) for m in range(n_futures)] for b in range(b_n)])
    seqs = seqs.reshape(b_n * n_futures, length + 1)
    start = np.repeat(rows, n_futures, axis=0)
    points, alive, _ = play_on(params, start, seqs[:, 0], seqs[:, 1:], expectimax)
    # play_on places seqs[:, 0], then seqs[:, 1], ...: ``length`` placements in all, the
    # last piece only seen as the next one
    return (points - death * ~alive).reshape(b_n, n_futures).astype(np.float64)


def died(y: np.ndarray, death: float) -> np.ndarray:
    """Which returns, priced at ``death`` points a death, are of games that ended within the
    window: those far below any points made. At ``death`` 0 a death costs only the rest of
    the window, and none can be told apart (all False)."""
    return y < -death / 2


def load_rollouts(path: str, death: float | None = None
                  ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, dict]:
    """What ``--save`` wrote: ``(rows, group, y (S, F), terms, meta)``. With ``death`` the
    returns are re-priced at that many points a game that ended within the window
    (``meta["death"]`` then says ``death``); None keeps the saved pricing."""
    data = dict(np.load(path, allow_pickle=False))
    meta = json.loads(str(data.pop("meta")))
    y = data["y"]
    if death is not None and death != meta["death"]:
        y = y + (meta["death"] - death) * died(y, meta["death"])
        meta["death"] = death
    return data["rows"], data["group"], y, data["terms"], meta


def held_out_groups(seed: int, n_groups: int, share: float) -> np.ndarray:
    """``(n_groups,)`` bool: the groups held out of the fit, drawn from ``(seed, 1)`` alone so
    a refit from saved rollouts holds out the same ones."""
    return np.random.default_rng([seed, 1]).random(n_groups) < share


def _worker(a):
    params, rows, f, length, ex, death, seed, keys = a
    return returns(params, rows, f, length, ex, death, seed, keys)


def fit(x: np.ndarray, y: np.ndarray, ridge: float = 1e-6) -> tuple[np.ndarray, float]:
    """Least squares of ``y`` on ``x`` and a constant: ``(coefficients, intercept)`` (a
    tiny ridge on the standardised features keeps constant columns harmless)."""
    mu, sd = x.mean(axis=0), x.std(axis=0)
    sd = np.where(sd > 0, sd, 1.0)
    z = (x - mu) / sd
    a = z.T @ z + ridge * len(y) * np.eye(z.shape[1])
    beta = np.linalg.solve(a, z.T @ (y - y.mean()))
    coef = beta / sd
    return coef, float(y.mean() - mu @ coef)


def evaluation(base: TetrisParams, coef: np.ndarray, points: float = 1.0,
               placement: np.ndarray | None = None) -> TetrisParams:
    """``base`` with its low-stack evaluation replaced by the fitted one, scaled by
    ``points``: the board terms at their fitted coefficients (``FEATURES`` order), and
    either the plan's points at 1 and no other per-placement term (``placement`` None:
    the fitted value of the board after the plan's points) or the fitted coefficients of
    the per-placement terms (``PLACEMENT_TERMS`` order: a fitted action value). Survival
    mode, well, death and search are kept."""
    c = dict(zip(FEATURES, coef * points, strict=True))
    w = dict(zip(TETRIS_TERMS, (0.0,) * len(TETRIS_TERMS), strict=True))
    if placement is None:
        w["points"] = points
    else:
        w.update(zip(PLACEMENT_TERMS, (float(v) for v in placement * points), strict=True))
    for k in BOARD_TERMS:
        w[k] = float(c[k])
    return TetrisParams(tuple(w[k] for k in TETRIS_TERMS), base.high_stack, base.well_column,
                        base.death, base.expectimax_plans,
                        tuple(float(c[k]) for k in SURFACE_TERMS))


def board_values(params: TetrisParams, rows: np.ndarray) -> np.ndarray:
    """The low-stack evaluation's board terms of each board, ``(B,)``, in its own units (its
    per-placement terms and points left out): the part of a plan's value its last board
    gives."""
    x = features(rows, params.well_column)
    w = dict(zip(TETRIS_TERMS, params.weights, strict=True))
    s = dict(zip(SURFACE_TERMS, params.surface or (0.0,) * len(SURFACE_TERMS), strict=True))
    return x @ np.array([w[k] for k in BOARD_TERMS] + [s[k] for k in SURFACE_TERMS])


def within(group: np.ndarray, v: np.ndarray) -> np.ndarray:
    """``v`` minus its group's mean (rows: ``v`` may be 2-D)."""
    _, inv, counts = np.unique(group, return_inverse=True, return_counts=True)
    sums = np.zeros((counts.size,) + v.shape[1:])
    np.add.at(sums, inv, v)
    return v - (sums / counts.reshape((-1,) + (1,) * (v.ndim - 1)))[inv]


def chosen_deviations(group: np.ndarray, value: np.ndarray, realised: np.ndarray
                      ) -> np.ndarray:
    """Per group, the realised return of the sibling ``value`` ranks first (ties to the
    lower index) minus the group's mean realised return, ``(groups,)``."""
    dev = within(group, realised)
    order = np.lexsort((-value, group))  # by group, best value first, ties to the lower index
    g = group[order]
    return dev[order[np.r_[True, g[1:] != g[:-1]]]]


def choice_gain(group: np.ndarray, value: np.ndarray, realised: np.ndarray) -> float:
    """Mean over groups of the realised return of the sibling ``value`` ranks first, minus
    the group's mean realised return: the points a chooser by ``value`` wins over a random
    sibling."""
    return float(chosen_deviations(group, value, realised).mean())


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--db", help="the registry whose runs give the boards")
    ap.add_argument("--label", action="append", help="runs' labels or ids")
    ap.add_argument("--weights", default="surface",
                    help="the rollout teacher's evaluation: a shipped name or a file")
    ap.add_argument("--boards", type=int, default=4000)
    ap.add_argument("--perturb", type=int, default=2)
    ap.add_argument("--top", type=int, default=6)
    ap.add_argument("--siblings", type=int, default=0,
                    help="fit on sibling boards (one piece placed this many ways on each "
                         "board, common futures), within each group; 0: on the boards")
    ap.add_argument("--fit", choices=("value", "action"), default="value",
                    help="with --siblings: fit the board terms alone (value: the plan's "
                         "points at 1) or the placement's terms too (action)")
    ap.add_argument("--futures", type=int, default=4)
    ap.add_argument("--length", type=int, default=100)
    ap.add_argument("--expectimax", type=int, default=16)
    ap.add_argument("--death", type=float, default=4000.0,
                    help="points a game that ends within the window forfeits (with --load: "
                         "the saved returns re-priced)")
    ap.add_argument("--drop", action="append", default=[], choices=FEATURES,
                    help="a board term left out of the fit (weight 0, so the kernels skip "
                         "it where they can: misfits, a 7-piece search a board); repeatable")
    ap.add_argument("--held-out", type=float, default=0.2)
    ap.add_argument("--points-weight", type=float, default=1.0,
                    help="the scale of the written evaluation (the plan's points' weight)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--workers", type=int, default=1)
    ap.add_argument("--save", help="keep the boards and their returns here (.npz)")
    ap.add_argument("--load", help="fit on boards and returns a --save wrote (no rollouts)")
    ap.add_argument("--out", required=True, help="the evaluation file to write")
    args = ap.parse_args(argv)
    if args.fit == "action" and not (args.siblings or args.load):
        ap.error("--fit action needs --siblings")
    base = parse_tetris_weights(Path(tetris_weights_file(args.weights)).read_text())
    rng = np.random.default_rng(args.seed)
    if args.load:
        rows, group, y, terms, meta = load_rollouts(args.load, args.death)
        runs, seconds, sib = meta["runs"], meta["rollout seconds"], meta["siblings"]
        seed = meta["seed"]
        n_groups, futures_n, death = meta["boards"], y.shape[1], meta["death"]
    else:
        if not (args.db and args.label):
            ap.error("--db and --label are needed unless --load is given")
        pools, runs = [], []
        with Registry(args.db, create=False) as registry:
            for label in args.label:
                run_id = resolve_run(registry, label)["run_id"]
                runs.append(run_id)
                pools.append(load(registry, run_id)["boards"])
        pool = np.concatenate(pools)
        rows = pool[rng.choice(pool.shape[0], args.boards, replace=False)]
        rows = perturb(base, rows, rng.integers(0, args.perturb + 1, size=args.boards),
                       args.top, rng)
        sib, n_groups, futures_n, death = args.siblings, args.boards, args.futures, args.death
        seed = args.seed
        if sib:
            group, rows, terms = siblings(base, rows, sib, args.top, rng)
        else:
            group, terms = np.arange(n_groups), np.zeros((n_groups, len(PLACEMENT_TERMS)))
        t0 = time.perf_counter()
        chunks = np.array_split(np.arange(rows.shape[0]), max(args.workers, 1) * 4)
        jobs = [(base, rows[c], futures_n, args.length, args.expectimax, death, args.seed,
                 group[c]) for c in chunks if c.size]
        if args.workers > 1:
            with mp.get_context("fork").Pool(args.workers) as p:
                y = np.concatenate(p.map(_worker, jobs))
        else:
            y = np.concatenate([_worker(j) for j in jobs])
        seconds = time.perf_counter() - t0
        if args.save:
            meta = {"runs": runs, "rollout seconds": seconds, "siblings": sib,
                    "boards": n_groups, "death": death, "seed": args.seed,
                    "config": vars(args)}
            np.savez_compressed(args.save, rows=rows, group=group, y=y, terms=terms,
                                meta=json.dumps(meta))
    x = features(rows, base.well_column)
    dropped = [FEATURES.index(t) for t in args.drop]
    x[:, dropped] = 0  # a constant column: the fit gives it no weight (set to 0.0 below)
    # held out by group, drawn after the boards so a --load refit holds out the same ones
    test = held_out_groups(seed, n_groups, args.held_out)[group]
    mean = y.mean(axis=1)
    placement = None
    if sib:
        # the value's level is the same for every sibling: only differences are fitted
        if args.fit == "action":
            # the target is the placement's points and the return after it
            xa = np.column_stack([terms, x])
            coef_a, _ = fit(within(group[~test], xa[~test]),
                            within(group[~test], (terms[:, 2] + mean)[~test]))
            placement, coef = coef_a[:len(PLACEMENT_TERMS)], coef_a[len(PLACEMENT_TERMS):]
        else:
            coef, _ = fit(within(group[~test], x[~test]), within(group[~test], mean[~test]))
        intercept = float((mean[~test] - x[~test] @ coef).mean())
    else:
        coef, intercept = fit(x[~test], mean[~test])
    coef[dropped] = 0.0
    pred = x[test] @ coef + intercept
    err = pred - mean[test]
    # the error of a board's mean return as an estimate of its expectation
    noise = np.sqrt((y[test].var(axis=1, ddof=1) / futures_n).mean())
    rmse = float(np.sqrt((err ** 2).mean()))
    spread = float(mean[test].std())
    params = evaluation(base, coef, args.points_weight, placement)
    report = {
        "runs": runs, "boards": int(rows.shape[0]), "held out": int(test.sum()),
        "futures": futures_n, "death": death, "fit": args.fit if sib else "value",
        "rollout seconds": round(seconds, 1), "mean return": round(float(mean.mean()), 1),
        "deaths": round(float(died(y, death).mean()), 4),
        "held-out RMSE against the futures' mean": round(rmse, 1),
        "the mean's own error (futures' spread / sqrt(F))": round(float(noise), 1),
        "held-out spread of the mean": round(spread, 1),
        "R2 against the futures' mean": round(1 - rmse ** 2 / spread ** 2, 3) if spread
        else None,
    }
    if sib:
        g, real = group[test], (terms[:, 2] + mean)[test]
        d = within(g, real)
        ours = terms[test] @ placement + pred if placement is not None \
            else terms[test, 2] + pred
        bw = dict(zip(TETRIS_TERMS, base.weights, strict=True))
        theirs = (terms[test] @ np.array([bw[k] for k in PLACEMENT_TERMS])
                  + board_values(base, rows[test]))
        report.update({
            "held-out sibling spread (within groups)": round(float(d.std()), 1),
            "held-out RMSE within groups": round(float(np.sqrt(
                ((within(g, ours) - d) ** 2).mean())), 1),
            "points won choosing by the fit": round(choice_gain(g, ours, real), 2),
            "points won choosing by the base evaluation": round(choice_gain(g, theirs, real), 2),
            "points won choosing by the realised mean (the bound)": round(
                choice_gain(g, real, real), 2)})
        if placement is not None:
            report["placement coefficients"] = {
                k: round(float(v), 3) for k, v in zip(PLACEMENT_TERMS, placement, strict=True)}
    report.update({
        "coefficients (points per unit)": {k: round(float(v), 3)
                                           for k, v in zip(FEATURES, coef, strict=True)},
        "intercept": round(intercept, 1)})
    # no term dropped: the config as it was before --drop, so the files written then are
    # rewritten byte for byte (a refit's --drop comes last)
    config = {k: v for k, v in vars(args).items() if k != "drop" or args.drop}
    if args.load:
        # a refit reads only these; the rollouts' own options are theirs, below
        config = {k: config[k] for k in ("weights", "fit", "death", "held_out",
                                          "points_weight", "load", "out", "drop")
                  if k in config}
    opt = {"method": "benchmarks/fitted_value.py: least squares of rollout returns on the "
                     "evaluation's terms", "config": config}
    if args.load:
        opt["rollouts"] = {"config": meta.get("config"),
                           "sha256": hashlib.sha256(Path(args.load).read_bytes()).hexdigest()}
    elif args.save:
        opt["rollouts"] = {"sha256": hashlib.sha256(Path(args.save).read_bytes()).hexdigest()}
    out = {"evaluation": params.to_dict(),
           "optimisation": {**opt,
                            # the timing left out: the same command writes the same bytes
                            "fit": {k: v for k, v in report.items()
                                    if k != "rollout seconds"}}}
    Path(args.out).write_text(json.dumps(out, indent=1) + "\n")
    print(json.dumps(report, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
