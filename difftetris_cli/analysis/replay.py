"""The replay page of one recorded episode: one self-contained HTML file (``show --html``).

The page is generated from the registry only: the ``runs`` row (its config), the
``episodes`` row (if the episode finished) and the episode's ``decisions`` rows (DESIGN §7).
Nothing else is read, so a run recorded by any version of the tool replays. What the
registry does and does not hold decides what the page can draw (docs/replay.md):

* the board before each decision, the current and next piece, the executed action and its
  points, ``chosen``, ``n_usable``, ``masked_fraction``, ``regret`` and ``latency_ms``;
* every candidate's rollout score and, where a critic took part, its critic value;
* a candidate's *first placement* only where the candidates are the 40 action ids (the
  ``expert`` and ``dqn`` planners: candidate ``k`` is action ``k``). The diffusion planners
  (v1, v2) record the K candidates' scores but not their plans, so of their candidates only
  the chosen one's placement (the executed action) is known and drawn;
* the chosen plan (``decisions.plan``, where the run recorded it): its H placements,
  replayed here on the board with the pieces it was planned for, drawn beside what was
  really played at the next H decisions, and the first step where the two part.

Everything the page draws is computed here with the game engine, so the page's script only
decodes and displays: piece cells are precomputed cell indices, the ranking of candidates
is this module's. The data travel as one JSON object inside the page; the bulky columns
are base64 of little-endian binary arrays (the registry's packed boards verbatim, the
float32 score arrays verbatim), which keeps a 2000-decision episode at K=64 near 1.5 MB.
"""

from __future__ import annotations

import base64
import html
import json
from collections.abc import Sequence
from importlib import resources
from pathlib import Path
from typing import Any

import numpy as np

from ..errors import UserError
from ..game import engine as T
from ..planning.base import Plan
from .statistics import decode_scores

REPLAY_TOP = 5
"""Candidates the page lists per decision (by rollout score; the chosen one is added)."""
REPLAY_LARGEST_REGRET = 12
"""Decisions of largest regret the page offers as jumps."""
ACTION_CANDIDATE_PLANNERS = ("expert", "dqn")
"""Planners whose K candidates are the 40 action ids (their first placements are known)."""
NO_CELL = 255
"""Padding of a cell list (a placement that is infeasible or unknown has no cells)."""
NO_CANDIDATE = 0xFFFF
"""Padding of a decision's ranked-candidate list."""
TEMPLATE = "replay_template.html"
DATA_MARK = "/*__REPLAY_DATA__*/null"
TITLE_MARK = "__REPLAY_TITLE__"
FORMAT_VERSION = 1


def _b64(array: np.ndarray) -> str:
    return base64.b64encode(np.ascontiguousarray(array).tobytes()).decode("ascii")


def _config(run: dict[str, Any]) -> dict[str, Any]:
    try:
        cfg = json.loads(run.get("config") or "{}")
    except json.JSONDecodeError:
        return {}
    return cfg if isinstance(cfg, dict) else {}


def ranked_candidates(rollout: np.ndarray, chosen: int, top: int) -> list[int]:
    """The ``top`` usable candidates by rollout score (ties to the lower index), then the
    chosen candidate if it is not among them (as ``show`` lists them)."""
    finite = np.flatnonzero(np.isfinite(rollout))
    ranked = [int(k) for k in finite[np.argsort(-rollout[finite], kind="stable")][:top]]
    if 0 <= chosen < len(rollout) and chosen not in ranked:
        ranked.append(int(chosen))
    return ranked


def placement_cells(board: np.ndarray, piece: int, action: int) -> list[int]:
    """Cell indices (``y * 10 + x``) of ``piece`` locked by ``action`` on ``board``; empty
    when the action is infeasible there."""
    if not 0 <= action < T.N_ACTIONS:
        return []
    sim = T.placement(board, piece, action)
    return [int(i) for i in np.flatnonzero(sim["cells"].reshape(-1))] if sim["feasible"] else []


def _cells_row(cells: Sequence[int]) -> list[int]:
    return list(cells)[:4] + [NO_CELL] * (4 - min(4, len(cells)))


def plan_payload(decisions: Sequence[dict[str, Any]]) -> dict[str, Any] | None:
    """The chosen plans' part of the page's data; None when no decision has a plan.

    L is the longest recorded plan. Per decision ``i`` and plan step ``h < L`` (base64,
    ``-1`` / ``NO_CELL`` padded): ``plan_actions`` and ``plan_pieces`` int8; ``plan_boards``
    25 bytes, the packed board the plan expected before its step h (step 0: the real board),
    replayed with the engine from the decision's board; ``plan_cells`` 4 uint8 cells of
    step h's placement there (none where it is infeasible or past the imagined game's end).
    ``plan_part[i]``: the first step h at which the imagined future and the real one part
    (the plan's piece or action is not the one played at decision ``i + h``, or the record
    has no decision ``i + h``); the plan's length where it was played to its end; -1 where
    decision ``i`` has no plan.
    """
    plans = [Plan.from_json(d.get("plan")) for d in decisions]
    if not any(p is not None for p in plans):
        return None
    n = len(decisions)
    L = max(len(p.actions) for p in plans if p is not None)
    actions = np.full((n, L), -1, dtype=np.int8)
    pieces = np.full((n, L), -1, dtype=np.int8)
    boards = np.zeros((n, L, 25), dtype=np.uint8)
    cells = np.full((n, L, 4), NO_CELL, dtype=np.uint8)
    part = np.full(n, -1, dtype=np.int16)
    real_piece = [int(d["piece"]) for d in decisions]
    real_action = [int(d["action"]) for d in decisions]
    for i, plan in enumerate(plans):
        if plan is None:
            continue
        h_len = len(plan.actions)
        actions[i, :h_len] = plan.actions
        pieces[i, :h_len] = [p if 0 <= p < T.N_PIECES else -1 for p in plan.pieces]
        part[i] = next((h for h in range(h_len)
                        if i + h >= n or plan.pieces[h] != real_piece[i + h]
                        or plan.actions[h] != real_action[i + h]), h_len)
    # the plans replayed side by side, one step at a time, from the recorded boards
    rows = T.pack_rows(np.stack([T.unpack_board_bytes(bytes(d["board"])) for d in decisions]))
    live = part >= 0
    for h in range(L):
        idx = np.flatnonzero(live & (pieces[:, h] >= 0))
        if idx.size == 0:
            break
        boards[idx, h] = np.packbits(T.unpack_rows(rows[idx]).reshape(idx.size, -1), axis=1)
        p, a = pieces[idx, h].astype(np.int64), actions[idx, h].astype(np.int64)
        ok = a >= 0
        ok[ok] = T.valid_mask_rows(rows[idx[ok]], p[ok])[np.arange(ok.sum()), a[ok]]
        live[idx[~ok]] = False  # past the imagined game's end, or an infeasible action
        idx, p, a = idx[ok], p[ok], a[ok]
        if idx.size == 0:
            continue
        top = T.landing_rows(rows[idx], p, a)
        piece_rows = np.zeros((idx.size, T.ROWS), dtype=np.int32)
        for j in range(4):  # the piece's row masks where it locks (none below its height)
            masks = T.PIECE_ROWS[p, a, j]
            at = np.minimum(top + j, T.ROWS - 1)
            piece_rows[np.arange(idx.size), at] |= np.where(top + j < T.ROWS, masks, 0)
        cells[idx, h] = np.nonzero(T.unpack_rows(piece_rows).reshape(idx.size, -1))[1] \
            .reshape(idx.size, 4)
        rows[idx] = T.place_rows(rows[idx], p, a)[0]
    return {"plan_len": int(L), "plan_actions": _b64(actions), "plan_pieces": _b64(pieces),
            "plan_boards": _b64(boards), "plan_cells": _b64(cells),
            "plan_part": [int(p) for p in part]}


def replay_payload(run: dict[str, Any], episode_row: dict[str, Any] | None,
                   decisions: Sequence[dict[str, Any]], top: int = REPLAY_TOP,
                   start: int = 0) -> dict[str, Any]:
    """The page's data (a JSON-ready dict) of one episode's ``decisions`` rows (step order).

    Binary columns (base64, little-endian), per decision ``i``:
    ``board`` 25 bytes (the registry's packed board); ``played`` 4 uint8 cells of the
    executed placement (``NO_CELL`` padded); ``ranked`` ``top + 1`` uint16 candidate
    indices (``NO_CANDIDATE`` padded); ``ghosts`` ``(top + 1) * 4`` uint8 cells of those
    candidates' first placements (only when ``candidates == "actions"``); ``rollout`` and
    ``critic`` K float32 scores (``-inf`` unusable; ``critic`` NaN where not recorded,
    None when no decision has one); ``plans`` the chosen plans (``plan_payload``; None
    when the run recorded none).
    """
    if not decisions:
        raise UserError("the episode has no recorded decisions")
    if top < 0:
        raise UserError(f"--top must be >= 0 (got {top})")
    cfg = _config(run)
    planner = cfg.get("planner", "diffusion")
    actions_as_candidates = planner in ACTION_CANDIDATE_PLANNERS
    n = len(decisions)
    rollout = decode_scores([d["rollout_scores"] for d in decisions])
    has_critic = any(d["dqn_values"] is not None for d in decisions)
    critic = decode_scores([d["dqn_values"] for d in decisions]) if has_critic else None
    k = rollout.shape[1]
    if critic is not None and critic.shape[1] != k:  # a critic row of another width
        padded = np.full((n, k), np.nan)
        w = min(k, critic.shape[1])
        padded[:, :w] = critic[:, :w]
        critic = padded

    boards = np.zeros((n, 25), dtype=np.uint8)
    played = np.full((n, 4), NO_CELL, dtype=np.uint8)
    ranked = np.full((n, top + 1), NO_CANDIDATE, dtype="<u2")
    ghosts = np.full((n, top + 1, 4), NO_CELL, dtype=np.uint8)
    for i, d in enumerate(decisions):
        blob = bytes(d["board"])
        boards[i] = np.frombuffer(blob, dtype=np.uint8)[:25]
        board = T.unpack_board_bytes(blob)
        piece, action = int(d["piece"]), int(d["action"])
        played[i] = _cells_row(placement_cells(board, piece, action))
        cands = ranked_candidates(rollout[i], int(d["chosen"]), top)
        ranked[i, :len(cands)] = cands
        if actions_as_candidates:
            for j, c in enumerate(cands):
                ghosts[i, j] = _cells_row(placement_cells(board, piece, c))

    regret = np.array([float(d["regret"]) for d in decisions])
    by_regret = np.argsort(-regret, kind="stable")
    largest = [int(i) for i in by_regret[:REPLAY_LARGEST_REGRET] if regret[i] > 0]
    # the diffusion planner's own options mean nothing to a planner of action candidates
    keys = (("planner", "seed", "max_steps") if actions_as_candidates else
            ("planner", "denoiser", "constraint", "rerank", "K", "H", "S", "tau", "alpha",
             "futures", "seed", "max_steps"))
    shown_cfg = {key: cfg[key] for key in keys if key in cfg}
    return {
        "format": FORMAT_VERSION,
        "run": {"run_id": run["run_id"], "label": run.get("label"),
                "status": run.get("status"), "config": shown_cfg},
        "episode": int(decisions[0]["episode"]),
        "finished": None if episode_row is None else {
            "score": int(episode_row["score"]), "steps": int(episode_row["steps"]),
            "lines": int(episode_row["lines"]), "termination": episode_row["termination"]},
        "candidates": "actions" if actions_as_candidates else "plans",
        "K": int(k), "top": int(top), "n": n, "start": int(min(max(start, 0), n - 1)),
        "piece_names": T.PIECE_NAMES,
        "piece_shapes": [["".join("1" if c else "0" for c in row) for row in rots[0]]
                         for rots in T.ROTATIONS],
        "step": [int(d["step"]) for d in decisions],
        "piece": [int(d["piece"]) for d in decisions],
        "next": [int(d["next_piece"]) for d in decisions],
        "action": [int(d["action"]) for d in decisions],
        "chosen": [int(d["chosen"]) for d in decisions],
        "n_usable": [int(d["n_usable"]) for d in decisions],
        "masked": [round(float(d["masked_fraction"]), 6) for d in decisions],
        "regret": [float(r) for r in regret],
        "latency_ms": [round(float(d["latency_ms"]), 3) for d in decisions],
        "points": [int(d["points"]) for d in decisions],
        "lines": [int(d["lines"]) for d in decisions],
        "largest_regret": largest,
        "board": _b64(boards),
        "played": _b64(played),
        "ranked": _b64(ranked),
        "ghosts": _b64(ghosts) if actions_as_candidates else None,
        "rollout": _b64(rollout.astype("<f4")),
        "critic": None if critic is None else _b64(critic.astype("<f4")),
        "plans": plan_payload(decisions),
    }


def render_page(payload: dict[str, Any]) -> str:
    """The page: the template with the payload inlined (no file or network it needs)."""
    template = resources.files(__package__).joinpath(TEMPLATE).read_text(encoding="utf-8")
    # "<" escaped so that no label can close the script element the data sit in
    data = json.dumps(payload, separators=(",", ":"), allow_nan=False).replace("<", "\\u003c")
    run = payload["run"]
    title = f"{run['label'] or run['run_id']} · episode {payload['episode']} · difftetris replay"
    if DATA_MARK not in template or TITLE_MARK not in template:
        raise RuntimeError(f"{TEMPLATE} lacks its placeholders")
    return template.replace(TITLE_MARK, html.escape(title)).replace(DATA_MARK, data)


def write_replay(path: str | Path, run: dict[str, Any], episode_row: dict[str, Any] | None,
                 decisions: Sequence[dict[str, Any]], top: int = REPLAY_TOP,
                 start: int = 0) -> int:
    """Write the replay page of ``decisions`` to ``path``; returns the file's size in bytes."""
    text = render_page(replay_payload(run, episode_row, decisions, top=top, start=start))
    data = text.encode("utf-8")
    Path(path).write_bytes(data)
    return len(data)
