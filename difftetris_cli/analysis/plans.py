"""What the planner expected against what happened, from the recorded plans.

Every decision records its chosen plan (``decisions.plan``: H actions and the pieces they
were planned for). ``plan_reality`` lines each plan up with the decisions really played
after it, in the same episode:

* ``followed``: how many of the plan's placements were really played, in order, before
  the first that differs (an imagined piece that did not come, or another action for it);
* ``pieces_right``: how many of the plan's imagined pieces (positions 3..H) came;
* ``imagined_points``: the points the plan makes on its own pieces (replayed from the
  decision's board), and ``real_points``: the points really made over the same number
  of placements (fewer where the episode ended first);
* ``optimism`` = imagined - real: how far the imagined future flatters itself.

The numbers answer where a longer horizon parts from the real game, and whether its
tail's points are to be believed.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import pandas as pd

from ..game import engine as T
from ..planning.base import Plan
from ..runs.registry import Registry

COLUMNS = ["episode", "step", "H", "followed", "pieces_right", "imagined_points",
           "real_points", "optimism"]


def plan_reality(registry: Registry, run_id: str) -> pd.DataFrame:
    """One row per decision with a recorded plan (episode, step, H, followed,
    pieces_right, imagined_points, real_points, optimism); empty for runs without plans."""
    columns = {c.name for c in registry.db["decisions"].columns}
    if "plan" not in columns:  # a registry from before plans were recorded
        return pd.DataFrame(columns=COLUMNS)
    rows = list(registry.db.query(
        "SELECT episode, step, piece, action, board, points, plan FROM decisions "
        "WHERE run_id = ? ORDER BY episode, step", [run_id]))
    out: list[dict[str, Any]] = []
    by_ep: dict[int, list[dict[str, Any]]] = {}
    for r in rows:
        by_ep.setdefault(int(r["episode"]), []).append(r)
    for ep, ds in by_ep.items():
        pieces = np.array([d["piece"] for d in ds])
        actions = np.array([d["action"] for d in ds])
        points = np.array([d["points"] for d in ds])
        plans = [Plan.from_json(d.get("plan")) for d in ds]
        idx = [t for t, p in enumerate(plans) if p is not None]
        if not idx:
            continue
        acts = np.array([plans[t].actions for t in idx])  # (n, H) with -1 after a death
        pcs = np.array([plans[t].pieces for t in idx])
        boards = np.stack([T.unpack_board_bytes(ds[t]["board"]) for t in idx])
        rep = T.replay_plans(T.pack_rows(boards), acts, pcs)
        H = acts.shape[1]
        for i, t in enumerate(idx):
            n_real = min(H, len(ds) - t)
            real_p, real_a = pieces[t:t + n_real], actions[t:t + n_real]
            planned = acts[i, :n_real] >= 0
            same = (pcs[i, :n_real] == real_p) & (acts[i, :n_real] == real_a) & planned
            followed = int(np.argmin(same)) if not same.all() else n_real
            n_imagined = max(0, min(H, n_real) - 2)
            right = int((pcs[i, 2:2 + n_imagined] == real_p[2:2 + n_imagined]).sum())
            imagined = float(rep.points[i])
            real = float(points[t:t + int(rep.placements[i])].sum())
            out.append({"episode": ep, "step": int(ds[t]["step"]), "H": H,
                        "followed": followed, "pieces_right": right,
                        "imagined_points": imagined, "real_points": real,
                        "optimism": imagined - real})
    return pd.DataFrame(out, columns=COLUMNS)


def plan_summary(frame: pd.DataFrame) -> dict[str, float]:
    """The run's means: placements followed, imagined pieces that came (as a share of
    the imagined positions), imagined and real points per plan, optimism, and the share
    of plans followed to their end."""
    if frame.empty:
        return {}
    H = int(frame["H"].iloc[0])
    imagined_positions = max(H - 2, 0)
    return {"decisions": int(len(frame)), "H": H,
            "followed": float(frame["followed"].mean()),
            "followed_to_end": float((frame["followed"] >= H).mean()),
            "pieces_right": (float(frame["pieces_right"].mean()) / imagined_positions
                             if imagined_positions else float("nan")),
            "imagined_points": float(frame["imagined_points"].mean()),
            "real_points": float(frame["real_points"].mean()),
            "optimism": float(frame["optimism"].mean())}
