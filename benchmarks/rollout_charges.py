"""Where the rollout tail (``--rerank score --tail teacher``) charged deaths, per run.

A decision of the rollout planner holds a death charge when some rollout of its best
prefixes died: the prefixes not rolled out then pay the worst dying share, at least the
death cost (10,100) over M, so the median recorded score falls that far below the best.
Without a charge every score is a ply value, within a few hundred of the best. The script
counts the decisions whose best and median score are more than ``--gap`` apart, overall
and by the stack height (outside the well) of the board the decision was taken on, and
lists where each run's games ended.

    .venv/bin/python benchmarks/rollout_charges.py --db data/horizon.db \
        --label "Rollout (H=16, M=4), 20 episodes"
"""

from __future__ import annotations

import argparse
import json

import numpy as np

from difftetris_cli.analysis.compare import resolve_run
from difftetris_cli.analysis.table import episodes_frame
from difftetris_cli.game import engine as T
from difftetris_cli.game.expert import stack_height
from difftetris_cli.runs.registry import Registry

BANDS = ((0, 12), (12, 15), (15, T.ROWS + 1))


def charges(registry: Registry, run_id: str, gap: float) -> dict[str, object]:
    rows = list(registry.db.query(
        "SELECT board, rollout_scores FROM decisions WHERE run_id = ?", [run_id]))
    boards = np.stack([T.unpack_board_bytes(r["board"]) for r in rows])
    height = stack_height(T.pack_rows(boards), 9)
    charged = np.zeros(len(rows), dtype=bool)
    for i, r in enumerate(rows):
        s = np.frombuffer(r["rollout_scores"], dtype="<f4")
        s = s[np.isfinite(s)]
        charged[i] = s.size > 1 and float(s.max() - np.median(s)) > gap
    out: dict[str, object] = {"decisions": len(rows), "charged": float(charged.mean())}
    for lo, hi in BANDS:
        band = (height >= lo) & (height < hi)
        out[f"stack {lo}-{hi - 1}"] = (f"{charged[band].mean():.1%} of {band.mean():.1%}"
                                       if band.any() else "—")
    eps = episodes_frame(registry, run_id)
    out["deaths at"] = eps["steps"][eps["termination"] != "max_steps"].astype(int).tolist()
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--db", required=True)
    ap.add_argument("--label", action="append", required=True)
    ap.add_argument("--gap", type=float, default=1000.0)
    args = ap.parse_args()
    with Registry(args.db, create=False) as registry:
        for label in args.label:
            run_id = resolve_run(registry, label)["run_id"]
            print(json.dumps({"label": label, **charges(registry, run_id, args.gap)}))


if __name__ == "__main__":
    main()
