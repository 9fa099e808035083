"""Were a run's recorded decisions of one kind right? Each against its best alternative,
both played on by the teacher over common futures, counted in the game's own points.

A rollout check of a decision class (Bertsekas' policy improvement, offline): for a
sample of the run's decisions of class ``--class``, the recorded placement and the
class's alternative are each played, and the game is played on from both boards by the
teacher (the ``--weights`` evaluation's two-piece search, ``--expectimax`` plans continued
over the third piece) for ``--length`` placements over ``--futures`` piece sequences. The
sequences start with the recorded next piece and are the same for both placements of a
decision (common random numbers), so the difference is the placement's, not the pieces'.
The value of a branch is the points from the decision on, the placement's own included;
a game that ends scores nothing more. A mean difference (alternative − recorded) below 0
says the recorded placements were right for the play that follows them; above 0, that a
planner choosing them lost points there.

Classes, all on boards whose stack outside the well is below ``--high-stack`` (the
evaluation's mode switch, 13 for ``surface``):

* ``triple``: an I placed in the well that did not make a tetris (1-3 lines, or none and
  cells left in the well). Alternative: the teacher's best I placement outside the well
  that makes no new hole and keeps the stack below the switch (building on).
* ``junk``: a piece other than I placed in the well that left cells there and made no
  tetris. Alternative: as for ``triple``, for that piece.
* ``hole``: a placement that made a new hole (outside the well) and cleared nothing.
  Alternative: as for ``triple``.
* ``build``: an I placed outside the well with fewer than 4 rows ready for a tetris.
  Alternative: the teacher's best I placement in the well (the small clear taken now).

    .venv/bin/python benchmarks/decision_oracle.py --db data/horizon.db \\
        --label "Search H=4 surface s0 (children_top)" --class triple \\
        --decisions 200 --length 120 --futures 8
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from wasted_tetrises import WELL, holes, ready_rows  # noqa: E402

from difftetris_cli.analysis.compare import resolve_run  # noqa: E402
from difftetris_cli.game import engine as T  # noqa: E402
from difftetris_cli.game.expert import (  # noqa: E402
    TetrisParams,
    parse_tetris_weights,
    stack_height,
    tetris_scores_batch,
    tetris_weights_file,
)
from difftetris_cli.runs.registry import Registry  # noqa: E402

CLASSES = ("triple", "junk", "hole", "build")


def load(registry: Registry, run_id: str) -> dict[str, np.ndarray]:
    """A run's decisions in play order: boards ``(N, 20)`` and their pieces, next pieces,
    actions and lines."""
    rows = list(registry.db.query(
        "SELECT board, piece, next_piece, action, lines FROM decisions WHERE run_id = ? "
        "ORDER BY episode, step", [run_id]))
    return {"boards": T.pack_rows(np.stack([T.unpack_board_bytes(r["board"]) for r in rows])),
            **{k: np.array([r[k] for r in rows], dtype=np.int64)
               for k in ("piece", "next_piece", "action", "lines")}}


def touches_well(piece: np.ndarray, action: np.ndarray) -> np.ndarray:
    """Whether each placement ``(piece, action)`` has a cell in the well column."""
    return (np.bitwise_or.reduce(T.PIECE_ROWS[piece, action], axis=1) >> WELL) & 1 == 1


def select(d: dict[str, np.ndarray], cls: str, high_stack: int) -> np.ndarray:
    """The indices of the decisions of class ``cls`` (the module's docstring)."""
    boards, piece, action, lines = d["boards"], d["piece"], d["action"], d["lines"]
    after = T.place_rows(boards, piece, action)[0]
    low = stack_height(boards, WELL) < high_stack
    well = touches_well(piece, action)
    left = ((after >> WELL) & 1).any(axis=1)
    if cls == "triple":
        sel = (piece == 0) & well & (lines < 4) & ((lines > 0) | left)
    elif cls == "junk":
        sel = (piece != 0) & well & (lines < 4) & left
    elif cls == "hole":
        sel = (holes(after) > holes(boards)) & (lines == 0)
    elif cls == "build":
        sel = (piece == 0) & ~well & (ready_rows(boards) < 4)
    else:
        raise ValueError(f"unknown class {cls!r} (one of {', '.join(CLASSES)})")
    return np.flatnonzero(sel & low)


def teacher_scores(params: TetrisParams, rows: np.ndarray, piece: np.ndarray,
                   nxt: np.ndarray, expectimax: int) -> np.ndarray:
    """The teacher's scores of the 40 actions on each board, ``(B, 40)``, each root read by
    the evaluation's mode (``TetrisParams.root_arrays``), as ``eval`` plays it."""
    w, _, sw = params.root_arrays(rows)
    b = rows.shape[0]
    return tetris_scores_batch(rows, piece, nxt, w, np.full(b, params.high_stack),
                               np.full(b, params.death + T.DEFAULT_DEATH_PENALTY),
                               well_column=params.well_column, expectimax_plans=expectimax,
                               surface=sw)


def alternative(params: TetrisParams, board: np.ndarray, piece: int, nxt: int, cls: str,
                high_stack: int, expectimax: int) -> int | None:
    """The class's alternative action on one board (the module's docstring), or None where
    the class allows none."""
    cand = np.flatnonzero(T.valid_mask_rows(board[None], np.array([piece]))[0])
    well = touches_well(np.full(cand.size, piece), cand)
    cand = cand[well] if cls == "build" else cand[~well]
    if cand.size and cls != "build":
        after = T.place_rows(np.repeat(board[None], cand.size, 0), np.full(cand.size, piece),
                             cand)[0]
        clean = ((holes(after) <= holes(board[None])[0])
                 & (stack_height(after, WELL) < high_stack))
        cand = cand[clean]
    if cand.size == 0:
        return None
    sc = teacher_scores(params, board[None], np.array([piece]), np.array([nxt]), expectimax)[0]
    return int(cand[np.argmax(sc[cand])])


def futures(decisions: np.ndarray, n_futures: int, length: int, seed: int) -> np.ndarray:
    """The pieces after each decision's known next piece, ``(D, M, length)``: future ``m``
    of decision ``i`` is drawn from ``(seed, i, m)`` alone, so both branches share it."""
    return np.stack([[np.random.default_rng([seed, int(i), m]).integers(T.N_PIECES, size=length)
                      for m in range(n_futures)] for i in decisions])


def play_on(params: TetrisParams, rows: np.ndarray, piece: np.ndarray, seqs: np.ndarray,
            expectimax: int, alive: np.ndarray | None = None
            ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Play every board on by the teacher, all in one batched call per placement: board
    ``g`` places ``piece[g]``, then ``seqs[g, 0]``, ... (the last piece of ``seqs`` is only
    ever seen as the next one); boards not ``alive`` (default: all are) are left as they
    are. Returns the points made, whether the game is still on, and the boards at the
    end."""
    rows = rows.copy()
    cur = piece.copy()
    g = rows.shape[0]
    points = np.zeros(g, np.int64)
    alive = np.ones(g, bool) if alive is None else np.array(alive, bool)
    for k in range(seqs.shape[1]):
        idx = np.flatnonzero(alive)
        if idx.size == 0:
            break
        nxt = seqs[idx, k]
        act = np.argmax(teacher_scores(params, rows[idx], cur[idx], nxt, expectimax), axis=1)
        st = T.play_step(rows[idx], cur[idx], act, nxt)
        rows[idx[st.feasible]] = st.rows[st.feasible]
        points[idx] += st.points
        alive[idx] = st.feasible & ~st.game_over
        cur[idx] = nxt
    return points, alive, rows


def branch_values(params: TetrisParams, d: dict[str, np.ndarray], decisions: np.ndarray,
                  alts: np.ndarray, n_futures: int, length: int, expectimax: int,
                  seed: int) -> dict[str, np.ndarray]:
    """Points ``(D, 2, M)`` of the recorded placement (branch 0) and the alternative
    (branch 1) of each decision over its futures, with the games' ends and final stacks."""
    n = decisions.size
    seqs = futures(decisions, n_futures, length, seed)  # (D, M, L)
    gi = np.repeat(decisions, 2 * n_futures)
    first = np.stack([d["action"][decisions], alts], axis=1)  # (D, 2)
    act = np.repeat(first.reshape(-1), n_futures)
    st = T.play_step(d["boards"][gi], d["piece"][gi], act, d["next_piece"][gi])
    if not st.feasible.all():
        raise ValueError("a recorded or alternative placement is not feasible")
    seq = np.repeat(seqs[:, None], 2, axis=1).reshape(gi.size, length)
    # after the decision the known next piece is placed first, then the future's pieces
    nxt = d["next_piece"][gi]
    # a game the placement ended is not played on: it scores the placement's points alone
    points, alive, rows = play_on(params, st.rows, nxt, seq, expectimax, alive=~st.game_over)
    points = points + st.points
    return {"points": points.reshape(n, 2, n_futures), "alive": alive.reshape(n, 2, n_futures),
            "stack": stack_height(rows, WELL).reshape(n, 2, n_futures)}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--db", required=True)
    ap.add_argument("--label", required=True, help="a run's label or id")
    ap.add_argument("--class", dest="cls", choices=CLASSES, required=True)
    ap.add_argument("--weights", default="surface",
                    help="the teacher's evaluation: a shipped name or a weights file")
    ap.add_argument("--high-stack", type=int, default=13)
    ap.add_argument("--decisions", type=int, default=200, help="decisions sampled")
    ap.add_argument("--length", type=int, default=120, help="placements played on")
    ap.add_argument("--futures", type=int, default=8)
    ap.add_argument("--expectimax", type=int, default=0,
                    help="the teacher's plans continued over the third piece (0: none)")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args(argv)
    params = parse_tetris_weights(Path(tetris_weights_file(args.weights)).read_text())
    with Registry(args.db, create=False) as registry:
        run_id = resolve_run(registry, args.label)["run_id"]
        d = load(registry, run_id)
    pool = select(d, args.cls, args.high_stack)
    rng = np.random.default_rng(args.seed)
    sample = np.sort(rng.choice(pool, min(args.decisions, pool.size), replace=False))
    alts = [alternative(params, d["boards"][i], int(d["piece"][i]), int(d["next_piece"][i]),
                        args.cls, args.high_stack, args.expectimax) for i in sample]
    keep = np.array([a is not None for a in alts], bool)
    decisions = sample[keep]
    alts = np.array([a for a in alts if a is not None], np.int64)
    t0 = time.perf_counter()
    v = branch_values(params, d, decisions, alts, args.futures, args.length, args.expectimax,
                      args.seed)
    seconds = time.perf_counter() - t0
    pts = v["points"].astype(float)
    diff = (pts[:, 1] - pts[:, 0]).mean(axis=1)
    boot = rng.choice(diff, (2000, diff.size)).mean(axis=1)
    print(json.dumps({
        "label": args.label, "class": args.cls, "in the run": int(pool.size),
        "sampled": int(sample.size), "with an alternative": int(decisions.size),
        "futures": args.futures, "length": args.length, "expectimax": args.expectimax,
        "recorded points": round(float(pts[:, 0].mean()), 1),
        "alternative points": round(float(pts[:, 1].mean()), 1),
        "alternative - recorded": round(float(diff.mean()), 1),
        "95% CI": [round(float(np.percentile(boot, q)), 1) for q in (2.5, 97.5)],
        "alternative better": round(float((diff > 0).mean()), 3),
        "games ended, recorded": round(float((~v["alive"][:, 0]).mean()), 4),
        "games ended, alternative": round(float((~v["alive"][:, 1]).mean()), 4),
        "final stack, recorded": round(float(v["stack"][:, 0].mean()), 2),
        "final stack, alternative": round(float(v["stack"][:, 1].mean()), 2),
        "seconds": round(seconds, 1)}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
