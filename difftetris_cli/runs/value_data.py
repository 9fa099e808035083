"""Recorded games as the value's training data, and the ``train-value`` run.

Every finished episode of an eval run is a game: its decisions hold the board before each
placement, the pieces (c, n) and the points the placement made. A decision's target is
its truncated return, the points of the next ``steps`` placements (``value.training
.returns``); a game that ended forfeits the rest (the window simply holds fewer points).
Where a game was stopped by the placement cap instead, the last ``steps - 1`` decisions'
windows would be cut by the cap, not by the game, so they are left out (their targets are
not returns of the game). Games are read from any runs of any registries; each run's data
is digested (sha256 of its episodes' decisions as used), so a value checkpoint names
exactly what it learned from.
"""

from __future__ import annotations

import hashlib
import json
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from ..errors import UserError
from ..game import engine as T
from ..game.expert import stack_height
from ..planning.value.training import ValueTrainConfig, fit_value, returns
from .jobs import machine_record
from .lifecycle import run_lifecycle
from .progress import make_progress
from .registry import Registry, check_db_path, sha256_file


@dataclass
class Games:
    """The examples of a set of recorded games (one row per usable decision)."""

    rows: np.ndarray  # (n, 20) int32 board before the placement
    piece: np.ndarray  # (n,)
    next_piece: np.ndarray  # (n,)
    target: np.ndarray  # (n,) float64: points of the next `steps` placements
    game: np.ndarray  # (n,) int64: a key per (run, episode)
    step: np.ndarray  # (n,)
    left: np.ndarray  # (n,) placements left before the game ended (-1: reached the cap)
    stack: np.ndarray  # (n,) tallest column outside the well
    runs: list[dict[str, Any]]  # per run: run_id, db, episodes, decisions, sha256


def _run_rows(registry: Registry, run_id: str) -> tuple[list[dict], list[dict]]:
    row = registry.get_run(run_id)
    if row is None:
        raise UserError(f"no run with id {run_id!r} in {registry.path}")
    if row["command"] != "eval":
        raise UserError(f"run {run_id} is a {row['command']} run, not an eval run; its "
                        "records hold no games")
    episodes = list(registry.db.query(
        "SELECT episode, score, steps, termination FROM episodes WHERE run_id = ? "
        "ORDER BY episode", [run_id]))
    decisions = list(registry.db.query(
        "SELECT episode, step, piece, next_piece, board, points FROM decisions "
        "WHERE run_id = ? ORDER BY episode, step", [run_id]))
    return episodes, decisions


def load_games(sources: list[tuple[str, str]], steps: int) -> Games:
    """The examples of every finished episode of ``sources`` ((db path, run id) pairs)."""
    cols: dict[str, list[np.ndarray]] = {k: [] for k in (
        "rows", "piece", "next_piece", "target", "game", "step", "left", "stack")}
    runs: list[dict[str, Any]] = []
    key = 0
    for db, run_id in sources:
        with Registry(db, create=False) as registry:
            episodes, decisions = _run_rows(registry, run_id)
        by_ep: dict[int, list[dict]] = {}
        for d in decisions:
            by_ep.setdefault(int(d["episode"]), []).append(d)
        h = hashlib.sha256()
        used = 0
        for ep in episodes:
            ds = by_ep.get(int(ep["episode"]), [])
            if not ds:
                continue
            n = len(ds)
            pts = np.array([d["points"] for d in ds], dtype=np.int64)
            boards = np.stack([T.unpack_board_bytes(d["board"]) for d in ds])
            rows = T.pack_rows(boards).astype(np.int32)
            piece = np.array([d["piece"] for d in ds], dtype=np.int64)
            nxt = np.array([d["next_piece"] for d in ds], dtype=np.int64)
            for d in ds:
                h.update(d["board"])
            h.update(np.stack([piece, nxt, pts]).astype("<i8").tobytes())
            h.update(str(ep["termination"]).encode())
            target = returns(pts, steps)
            capped = ep["termination"] != "game_over"
            keep = np.arange(n) <= n - steps if capped else np.ones(n, bool)
            left = np.full(n, -1) if capped else n - np.arange(n)
            cols["rows"].append(rows[keep])
            cols["piece"].append(piece[keep])
            cols["next_piece"].append(nxt[keep])
            cols["target"].append(target[keep])
            cols["game"].append(np.full(int(keep.sum()), key))
            cols["step"].append(np.arange(n)[keep])
            cols["left"].append(left[keep])
            cols["stack"].append(stack_height(rows[keep], T.COLS - 1))
            key += 1
            used += 1
        if used == 0:
            raise UserError(f"run {run_id} in {db} has no finished episode to learn from")
        runs.append({"run_id": run_id, "db": str(db), "episodes": used,
                     "decisions": sum(len(v) for v in by_ep.values()),
                     "sha256": h.hexdigest()})
    cat = {k: np.concatenate(v) if v else np.zeros(0) for k, v in cols.items()}
    return Games(cat["rows"].reshape(-1, T.ROWS).astype(np.int32), cat["piece"].astype(int),
                 cat["next_piece"].astype(int), cat["target"].astype(float),
                 cat["game"].astype(int), cat["step"].astype(int), cat["left"].astype(int),
                 cat["stack"].astype(int), runs)


def sources_of(db: str, run_ids: list[str], labels: list[str]) -> list[tuple[str, str]]:
    """(db, run id) of every named run and of every complete or interrupted eval run of
    each label (``--label``); at least one."""
    out = [(db, r) for r in run_ids]
    if labels:
        with Registry(db, create=False) as registry:
            for label in labels:
                found = [r["run_id"] for r in registry.runs("eval") if r["label"] == label]
                if not found:
                    raise UserError(f"no eval run labelled {label!r} in {db}")
                out += [(db, r) for r in found]
    if not out:
        raise UserError("name the games to learn from: --run RUN_ID or --label LABEL")
    return list(dict.fromkeys(out))


def run_train_value(cfg: ValueTrainConfig, sources: list[tuple[str, str]], out: str,
                    db: str) -> tuple[dict[str, Any], Games, Any]:
    """Fit V on the games of ``sources`` as a registered ``train-value`` run; save the
    checkpoint (its metadata: the options, the runs learned from and their sha256, the
    held-out error) and its JSON sidecar. Returns (summary, games, fitted)."""
    from ..planning.value.model import save_value

    cfg.validate()
    check_db_path(db)
    out_path = Path(out)
    if out_path.is_dir():
        raise UserError(f"--out {out} is a directory; give a file path")
    games = load_games(sources, cfg.steps)
    config = cfg.to_dict() | {"sources": [{k: r[k] for k in ("run_id", "sha256")}
                                          for r in games.runs]}
    with Registry(db) as registry:
        run_id = registry.start_run("train-value", config, label="value")
        t0 = time.perf_counter()
        with run_lifecycle(registry, run_id), make_progress() as progress:
            task = progress.add_task("train-value", total=cfg.epochs, info="")
            fitted = fit_value(
                cfg, games.rows, games.piece, games.next_piece, games.target, games.game,
                strata=(games.left >= 0).astype(np.int64),  # games that died, and the rest
                progress=lambda done, total, info: progress.update(task, completed=done,
                                                                   info=info),
                metrics=lambda epoch, row: registry.add_metrics(run_id, epoch, row))
            final = fitted.history[-1]
            # the checkpoint's bytes name the weights and how they were made (the options,
            # the records learned from), not this run's id or timings: a rerun gives them
            train_meta = config | {"examples": int(len(games.target)),
                                   "train_examples": int(len(fitted.train_idx)),
                                   "val_examples": int(len(fitted.val_idx)),
                                   "val_rmse": round(final["val_rmse"], 4),
                                   "train_rmse": round(final["train_rmse"], 4)}
            save_value(fitted.net, out_path, train_meta)
            digest = registry.add_artifact(out_path, "value", run_id, {
                "sources": config["sources"], "final": final})
            seconds = round(time.perf_counter() - t0, 1)
            registry.add_metrics(run_id, cfg.epochs, {"seconds": seconds})
            sidecar = out_path.with_suffix(".json")
            sidecar.write_text(json.dumps(train_meta | {
                "kind": "value", "run_id": run_id, "sha256": digest, "checkpoint": out_path.name,
                "history": fitted.history, "seconds": seconds,
                "runs": games.runs, "machine": machine_record()}, indent=2, sort_keys=True,
                default=str) + "\n")
    summary = {"run_id": run_id, "out": out, "sha256": digest, "examples": len(games.target),
               "games": int(len(np.unique(games.game))), "val_rmse": final["val_rmse"],
               "train_rmse": final["train_rmse"], "seconds": seconds,
               "target_mean": float(games.target.mean()),
               "target_std": float(games.target.std())}
    assert sha256_file(out_path) == digest
    return summary, games, fitted
