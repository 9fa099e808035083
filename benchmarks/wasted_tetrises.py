"""Where a run's lines that were not tetrises came from, from its recorded decisions.

For every decision of a run the script replays the recorded placement on the recorded
board and counts:

* the lines by clear size, and the tetris share (``analysis`` section 11's definition);
* the 1-3-line clears made by a vertical I in the well column (action 19 with the well in
  column 9): an I that could have been a tetris and was not, because a row among the four
  it reached was not full outside the well;
* of those, the ones where such a row held a hole (an empty cell below a filled one,
  outside the well): a row that no placement can complete while it is covered, so the
  I that reaches it cannot make a tetris;
* the placements that made a new hole without clearing a line, per 1,000 placements, and
  the share of them that had no alternative (every feasible placement of the piece outside
  the well column, clearing nothing, made a hole too);
* the points those I clears cost against tetrises (60 a tetris, against what they made);
* where each I arrived: the rows ready for a tetris on its board (rows full outside the
  well, consecutive upwards from the bottom of the well's open run; the vertical I in the
  well reaches exactly the four lowest rows of that run), and what the I did there;
* by mode (``--high-stack``, the evaluation's switch: 13 for ``surface``): the decisions
  whose stack outside the well was below it (the low-stack evaluation, or its guard band)
  and at or above it (El-Tetris), each with its lines in 1-3-line clears, its new holes
  and its placements that left cells in the well column without a tetris.

    .venv/bin/python benchmarks/wasted_tetrises.py --db data/horizon.db \\
        --label "Teacher (tetris), 20 episodes"
"""

from __future__ import annotations

import argparse
import json

import numpy as np

from difftetris_cli.analysis.compare import resolve_run
from difftetris_cli.game import engine as T
from difftetris_cli.game.expert import stack_height, tetris_board_features
from difftetris_cli.runs.registry import Registry

WELL = T.COLS - 1
WELL_I = 1 * 10 + WELL  # the vertical I (rotation 1) at the well column


def holes(rows: np.ndarray) -> np.ndarray:
    """Holes outside the well column, ``(B,)``: the ``tetris`` evaluation's holes (the well
    counted as filled)."""
    return tetris_board_features(rows, WELL)[:, 2]


def hole_rows(rows: np.ndarray) -> np.ndarray:
    """Per board and row, whether the row holds a hole outside the well, ``(B, 20)``."""
    other = rows & ~(1 << WELL)
    above = np.zeros_like(other)
    above[:, 1:] = np.bitwise_or.accumulate(other, axis=1)[:, :-1]
    return (above & ~other & T.FULL_ROW & ~(1 << WELL)) != 0


def well_bottom(rows: np.ndarray) -> np.ndarray:
    """The lowest row of the well column's open run from the top, ``(B,)`` (-1: none)."""
    filled = (rows >> WELL) & 1
    first = np.where(filled.any(axis=1), filled.argmax(axis=1), T.ROWS)
    return first - 1


def ready_rows(rows: np.ndarray) -> np.ndarray:
    """Rows ready for a tetris, ``(B,)``: full outside the well, consecutive upwards from
    the bottom of the well's open run (0 where that row is not full outside the well)."""
    outside = T.FULL_ROW & ~(1 << WELL)
    bottom = well_bottom(rows)
    ready = np.zeros(rows.shape[0], dtype=np.int64)
    for i in range(rows.shape[0]):
        r = bottom[i]
        while r >= 0 and rows[i, r] == outside:
            ready[i] += 1
            r -= 1
    return ready


READY_BANDS = ((0, 0), (1, 3), (4, 7), (8, T.ROWS))


def wasted(registry: Registry, run_id: str, high_stack: int = 13) -> dict[str, object]:
    rows = list(registry.db.query(
        "SELECT board, piece, action, lines, points FROM decisions WHERE run_id = ? "
        "ORDER BY episode, step", [run_id]))
    boards = T.pack_rows(np.stack([T.unpack_board_bytes(r["board"]) for r in rows]))
    piece = np.array([r["piece"] for r in rows])
    action = np.array([r["action"] for r in rows])
    lines = np.array([r["lines"] for r in rows])
    points = np.array([r["points"] for r in rows])
    n = len(rows)
    after = T.place_rows(boards, piece, action)[0]
    out: dict[str, object] = {"decisions": n}
    total = int(lines.sum())
    for k in (1, 2, 3, 4):
        out[f"lines in {k}-line clears"] = int(lines[lines == k].sum())
    out["tetris share"] = round(4 * int((lines == 4).sum()) / max(1, total), 4)
    small = (lines > 0) & (lines < 4)
    well_i = small & (piece == 0) & (action == WELL_I)
    out["1-3-line clears"] = int(small.sum())
    out["of them by an I in the well"] = int(well_i.sum())
    out["tetrises"] = int((lines == 4).sum())
    # the four rows the I reached: those ending at the well's bottom row before it landed
    bottom = well_bottom(boards)
    hr = hole_rows(boards)
    reach = np.zeros(n, dtype=bool)
    for i in np.flatnonzero(well_i):
        lo = bottom[i]
        reach[i] = lo >= 0 and hr[i, max(0, lo - 3): lo + 1].any()
    out["of them reaching a row with a hole"] = int(reach.sum())
    out["points those I clears lost against tetrises"] = int(60 * well_i.sum()
                                                            - points[well_i].sum())
    ready = ready_rows(boards)
    is_i = piece == 0
    out["I pieces"] = int(is_i.sum())
    for lo, hi in READY_BANDS:
        band = is_i & (ready >= lo) & (ready <= hi)
        out[f"I with {lo}-{hi} rows ready"] = {
            "share": round(float(band.sum()) / max(1, int(is_i.sum())), 3),
            "tetris": int((band & (lines == 4)).sum()),
            "1-3 lines": int((band & small).sum()), "none": int((band & (lines == 0)).sum())}
    out["mean rows ready"] = round(float(ready.mean()), 2)
    made = (holes(after) > holes(boards)) & (lines == 0)
    out["hole-making placements per 1000"] = round(1000 * made.mean(), 1)
    forced = 0
    for i in np.flatnonzero(made):
        mask = T.valid_mask_rows(boards[i: i + 1], piece[i: i + 1])[0]
        alt = np.flatnonzero(mask)
        alt = alt[(np.bitwise_or.reduce(T.PIECE_ROWS[piece[i], alt], axis=1) >> WELL) & 1 == 0]
        if alt.size == 0:
            forced += 1
            continue
        res = T.place_rows(np.repeat(boards[i: i + 1], alt.size, axis=0),
                           np.full(alt.size, piece[i]), alt)
        ok = (holes(res[0]) <= holes(boards[i: i + 1])[0]) & (res[1] == 0)
        forced += int(not ok.any())
    out["of them with no hole-free alternative"] = round(forced / max(1, int(made.sum())), 3)
    # a placement into the well column, not a tetris, that left the column not empty
    junk = ((T.PIECE_ROWS[piece, action] >> WELL & 1).any(axis=1) & (lines < 4)
            & ((after >> WELL) & 1).any(axis=1))
    high = stack_height(boards, WELL) >= high_stack
    for name, sel in (("below", ~high), ("at or above", high)):
        out[f"stack {name} {high_stack}"] = {
            "decisions": int(sel.sum()), "lines in 1-3-line clears": int(lines[sel & small].sum()),
            "new holes": int((made & sel).sum()), "cells left in the well": int((junk & sel).sum())}
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--db", required=True)
    ap.add_argument("--label", action="append", required=True)
    ap.add_argument("--high-stack", type=int, default=13,
                    help="the evaluation's mode switch, for the split by mode")
    args = ap.parse_args()
    with Registry(args.db, create=False) as registry:
        for label in args.label:
            run_id = resolve_run(registry, label)["run_id"]
            print(json.dumps({"label": label, **wasted(registry, run_id, args.high_stack)}))


if __name__ == "__main__":
    main()
