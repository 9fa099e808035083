"""How much could a richer value of the board still win? The noise floor of saved sibling
rollouts, and richer fits measured against it.

``benchmarks/fitted_value.py --siblings N --save FILE`` places one piece several ways on
each sampled board (a group of siblings) and plays every sibling on over the same F random
futures. The value is fitted within groups, so what it must explain is each sibling's
deviation from its group's mean return. Part of that deviation is the futures' noise: the
mean of F returns is not the expectation. With common futures, that noise is measured
directly, as each sibling's deviation varying from future to future (its variance over
the futures divided by F). What is left, the signal, is the most any function of the
board can explain (the teacher's play after it fixed).

This script reads such a file and reports, on the held-out groups (the same ones
``fitted_value.py --load`` holds out):

* the within-group spread of the futures' mean return after the sibling's placement, its
  noise and the signal;
* for each value (``linear``: fitted_value.py's fit; ``quadratic``: the terms and their
  pairwise products; ``by-stack``: the terms and the terms times the stack height), the
  held-out within-group RMSE and the part of it above the noise floor (the signal the
  value misses, ``sqrt(RMSE^2 - noise^2)``, 0 where the RMSE is at the floor);
* each value's choice gain, with its standard error over the groups, honestly measured:
  the sibling it ranks first is scored on the second half of the futures only, as are
  the rollouts' own teacher's evaluation and a chooser that knows the first half's mean
  (an estimate of what knowing the outcome is worth that is not flattered by noise).

    .venv/bin/python benchmarks/value_ceiling.py --load data/fitted_value_rollouts.npz \\
        --death 0 --drop misfits --drop bumpiness --drop height_excess_sq
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from fitted_value import (  # noqa: E402
    FEATURES,
    PLACEMENT_TERMS,
    board_values,
    chosen_deviations,
    died,
    features,
    held_out_groups,
    load_rollouts,
    within,
)

from difftetris_cli.game.expert import (  # noqa: E402
    TETRIS_TERMS,
    parse_tetris_weights,
    stack_height,
    tetris_weights_file,
)

VALUES = ("linear", "quadratic", "by-stack")


def noise_floor(group: np.ndarray, real: np.ndarray) -> dict:
    """``real (S, F)``: each sibling's realised return under each of its group's F common
    futures. Returns the within-group spread of the futures' mean, the noise of that mean
    (each sibling's within-group deviation, its variance over the futures / F, averaged;
    root) and the signal (``sqrt(spread^2 - noise^2)``, 0 where negative)."""
    dev = within(group, real)  # (S, F): future f's deviation from the group's mean under f
    f_n = real.shape[1]
    spread2 = float(dev.mean(axis=1).var())
    noise2 = float((dev.var(axis=1, ddof=1) / f_n).mean())
    return {"spread": spread2 ** 0.5, "noise": noise2 ** 0.5,
            "signal": max(spread2 - noise2, 0.0) ** 0.5}


def design(kind: str, x: np.ndarray, stack: np.ndarray) -> np.ndarray:
    """The columns a value of ``kind`` is fitted on, from the board terms ``x (S, n)`` and the
    stack heights ``stack (S,)``."""
    if kind == "linear":
        return x
    if kind == "quadratic":
        i, j = np.triu_indices(x.shape[1])
        return np.column_stack([x, x[:, i] * x[:, j]])
    if kind == "by-stack":
        return np.column_stack([x, x * stack[:, None]])
    raise ValueError(f"unknown value {kind!r} (one of {', '.join(VALUES)})")


def within_fit(group: np.ndarray, x: np.ndarray, y: np.ndarray, ridge: float) -> np.ndarray:
    """Coefficients of ``y`` on ``x`` within groups (each group's level removed), on
    standardised columns with a ridge of ``ridge`` times the sample size; constant columns
    get 0. Returns ``(n,)`` in ``x``'s own units."""
    sd = x.std(axis=0)
    live = sd > 0
    z = within(group, x[:, live] / sd[live])
    b = within(group, y)
    beta = np.linalg.solve(z.T @ z + ridge * len(y) * np.eye(z.shape[1]), z.T @ b)
    coef = np.zeros(x.shape[1])
    coef[live] = beta / sd[live]
    return coef


def second_half_gain(group: np.ndarray, score: np.ndarray, real: np.ndarray
                     ) -> tuple[float, float]:
    """The choice gain of ranking by ``score``, realised on the second half of the futures
    (``real (S, F)``, F >= 2) alone, and its standard error over the groups:
    ``(gain, se)``."""
    first = chosen_deviations(group, score, real[:, real.shape[1] // 2:].mean(axis=1))
    return float(first.mean()), float(first.std(ddof=1) / np.sqrt(first.size))


def gain(group: np.ndarray, score: np.ndarray, real: np.ndarray) -> str:
    """``second_half_gain`` as the report writes it: ``"14.68 +- 1.52"`` (gain, standard
    error)."""
    mean, se = second_half_gain(group, score, real)
    return f"{mean:.2f} +- {se:.2f}"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--load", required=True, help="sibling rollouts fitted_value.py --save wrote")
    ap.add_argument("--death", type=float, default=0.0,
                    help="points a game that ends within the window forfeits (the returns "
                         "re-priced, as fitted_value.py --death)")
    ap.add_argument("--drop", action="append", default=[], choices=FEATURES,
                    help="a board term left out of every value (repeatable)")
    ap.add_argument("--held-out", type=float, default=0.2)
    ap.add_argument("--weights", default=None,
                    help="the rollouts' teacher's evaluation (a shipped name or a file; "
                         "default: the one the rollouts' own config names)")
    ap.add_argument("--ridge", type=float, default=1e-3,
                    help="the ridge of the richer values (linear: fitted_value.py's 1e-6)")
    args = ap.parse_args(argv)
    rows, group, y, terms, meta = load_rollouts(args.load)
    if not meta["siblings"] or y.shape[1] < 2:
        ap.error(f"{args.load} holds no sibling rollouts with two or more futures")
    # the deaths counted at the saved pricing (at 0 they could not be told apart)
    ended = died(y, meta["death"]) if meta["death"] > 0 else None
    if ended is not None:
        y = y + (meta["death"] - args.death) * ended
    weights = args.weights or (meta.get("config") or {}).get("weights") or "surface"
    path = Path(tetris_weights_file(weights))
    if not path.is_file():
        ap.error(f"the rollouts' teacher's evaluation {weights} is not here (pass --weights)")
    base = parse_tetris_weights(path.read_text())
    well = base.well_column
    keep = [k for k, t in enumerate(FEATURES) if t not in args.drop]
    x = features(rows, well)[:, keep]
    stack = stack_height(rows, well).astype(np.float64)
    real = y + terms[:, 2:3]  # the sibling's placement's points, then the return after it
    test = held_out_groups(meta["seed"], meta["boards"], args.held_out)[group]
    g = group[test]
    # the value explains the return after the placement (its points are known exactly)
    floor = noise_floor(g, y[test])
    # the rollouts' own teacher's evaluation as a chooser (in its own units)
    bw = dict(zip(TETRIS_TERMS, base.weights, strict=True))
    theirs = terms @ np.array([bw[k] for k in PLACEMENT_TERMS]) + board_values(base, rows)
    report = {"rollouts": args.load, "siblings": int(rows.shape[0]),
              "held-out siblings": int(test.sum()), "futures": int(y.shape[1]),
              "death": args.death,
              "futures that ended within the window": None if ended is None
              else round(float(ended.mean()), 4),
              "terms": [FEATURES[k] for k in keep],
              "within-group spread of the futures' mean": round(floor["spread"], 1),
              "its noise (futures' spread / sqrt(F))": round(floor["noise"], 1),
              "signal (what any value of the board could explain)": round(floor["signal"], 1),
              "points won, second half, choosing by the first half's mean": gain(
                  g, real[test, : y.shape[1] // 2].mean(axis=1), real[test]),
              f"points won, second half, choosing by the teacher's evaluation ({weights})":
                  gain(g, theirs[test], real[test]),
              "values": {}}
    target = y.mean(axis=1)
    for kind in VALUES:
        cols = design(kind, x, stack)
        coef = within_fit(group[~test], cols[~test], target[~test],
                          1e-6 if kind == "linear" else args.ridge)
        score = cols[test] @ coef + terms[test, 2]  # the plan's points at 1, as the search
        rmse = float(np.sqrt(((within(g, cols[test] @ coef) - within(g, target[test])) ** 2
                              ).mean()))
        report["values"][kind] = {
            "columns": int(cols.shape[1]),
            "held-out RMSE within groups": round(rmse, 1),
            "above the noise floor": round(max(rmse ** 2 - floor["noise"] ** 2, 0.0) ** 0.5, 1),
            "points won, second half": gain(g, score, real[test])}
    print(json.dumps(report, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
