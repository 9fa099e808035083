"""Do the model's proposals limit the search planner? Every pair of the known pieces
searched, against the decisions a run recorded.

The search planner (``--tail search``) values only the K prefixes of the two known pieces
that the plan model proposes. This script takes recorded decisions of such a run, values
*every* feasible pair of placements of the two known pieces with the same search
(``game.score.expectimax_values``: the evaluation's ``expectimax_plans`` best pairs by
their two-placement value, each searched over the H - 2 unknown pieces, ``SEARCH_WIDTH``
placements a piece), and reports:

* how often the best pair's first placement is the one the run played;
* the value lost: the best value over every pair less the best over the pairs that start
  with the played placement (0 where the played one is the best), its mean, its 90th
  percentile and the share of decisions that lose more than a point.

A planner whose proposals hold the search's favourites loses nothing here. The run must
have been played with ``--tail search`` at H <= 5 and the evaluation ``--tetris-weights``
names (the script does not read it from the run).

    .venv/bin/python benchmarks/prefix_coverage.py --db data/horizon.db \\
        --label "Search H=4 fitted-nocol s0" --tetris-weights fitted-fast --states 200
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from decision_oracle import load  # noqa: E402

from difftetris_cli.analysis.compare import resolve_run  # noqa: E402
from difftetris_cli.game import engine as T  # noqa: E402
from difftetris_cli.game.expert import use_tetris_weights  # noqa: E402
from difftetris_cli.game.score import expectimax_values  # noqa: E402
from difftetris_cli.planning.causal.spec import SEARCH_EXACT_H, SEARCH_WIDTH  # noqa: E402
from difftetris_cli.runs.registry import Registry  # noqa: E402


def all_pairs(rows: np.ndarray, piece: int, next_piece: int
              ) -> tuple[np.ndarray, np.ndarray]:
    """Every feasible pair of placements of ``piece`` then ``next_piece`` on the one board
    ``rows (1, 20)``: ``(pairs (N, 2), dead (N,))``. A first placement that ends the game
    (a top-out, or no feasible placement of the next piece after it) is one pair with
    second action -1, dead; a pair whose second placement tops out is dead."""
    rows = np.asarray(rows, dtype=np.int32).reshape(1, T.ROWS)
    first = np.flatnonzero(T.valid_mask_rows(rows, np.array([piece]))[0])
    after, _, over = T.place_rows(np.repeat(rows, first.size, axis=0),
                                  np.full(first.size, piece), first)[:3]
    feasible = T.valid_mask_rows(after, np.full(first.size, next_piece))
    feasible[over] = False
    i, second = np.nonzero(feasible)
    ended = np.flatnonzero(~feasible.any(axis=1))
    _, _, over2 = T.place_rows(after[i], np.full(i.size, next_piece), second)[:3]
    pairs = np.concatenate([np.column_stack([first[i], second]),
                            np.column_stack([first[ended], np.full(ended.size, -1)])])
    dead = np.concatenate([over2, np.ones(ended.size, dtype=bool)])
    order = np.lexsort((pairs[:, 1], pairs[:, 0]))
    return pairs[order], dead[order]


def lost(rows: np.ndarray, piece: int, next_piece: int, played: int, H: int, plans: int,
         death_penalty: float) -> tuple[int, float]:
    """``(best first placement, value lost)`` of one decision: every pair searched (depth
    H - 2), the best pair's first placement (ties to the lower pair), and its value less
    the best value of the pairs that start with ``played``."""
    pairs, dead = all_pairs(rows, piece, next_piece)
    v = expectimax_values(rows, pairs, np.array([piece, next_piece]), dead, death_penalty,
                          plans, depth=H - 2, width=SEARCH_WIDTH)
    best = int(np.argmax(v))
    mine = v[pairs[:, 0] == played]
    return int(pairs[best, 0]), float(v[best] - mine.max())


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--db", required=True)
    ap.add_argument("--label", required=True, help="a search run's label or id")
    ap.add_argument("--tetris-weights", required=True,
                    help="the evaluation the run played by (a shipped name or a file)")
    ap.add_argument("--H", type=int, default=4, help="the run's horizon (3 to 5)")
    ap.add_argument("--death-penalty", type=float, default=100.0,
                    help="the run's --death-penalty")
    ap.add_argument("--states", type=int, default=200, help="decisions sampled")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args(argv)
    if not 3 <= args.H <= SEARCH_EXACT_H:
        ap.error(f"--H must be 3 to {SEARCH_EXACT_H} (the exact search)")
    params = use_tetris_weights(args.tetris_weights)
    with Registry(args.db, create=False) as registry:
        run_id = resolve_run(registry, args.label)["run_id"]
        d = load(registry, run_id)
    n = d["boards"].shape[0]
    pick = np.sort(np.random.default_rng(args.seed).choice(n, min(args.states, n),
                                                           replace=False))
    same, gaps = 0, []
    for k in pick:
        first, gap = lost(d["boards"][k:k + 1], int(d["piece"][k]), int(d["next_piece"][k]),
                          int(d["action"][k]), args.H, params.expectimax_plans,
                          args.death_penalty)
        same += first == int(d["action"][k])
        gaps.append(gap)
    gaps = np.array(gaps)
    print(json.dumps({
        "run": run_id, "tetris weights": args.tetris_weights, "H": args.H,
        "decisions": int(pick.size),
        "best first placement the one played": round(same / pick.size, 3),
        "value lost, mean": round(float(gaps.mean()), 3),
        "value lost, p90": round(float(np.percentile(gaps, 90)), 3),
        "decisions losing more than a point": round(float((gaps > 1).mean()), 3)}, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
