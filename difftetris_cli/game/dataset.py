"""Teacher data (DESIGN §3): expert episodes -> H-step training windows in an ``.npz``.

A window is ``(board_t, c_t, n_t) -> (a_t, ..., a_{t+H-1})`` from one episode;
positions past the episode's end are padded (action 0) and marked invalid in
``valid``. The file holds ``boards`` (N, 20, 10) bool, ``pieces`` and
``next_pieces`` (N,), ``actions`` (N, H) int8, ``valid`` (N, H) bool,
``plan_pieces`` (N, H) int8 (the piece each window position places: c, n, then the
episode's true later pieces; format v2 only), ``episode`` and ``step`` (N,), and ``meta``
(one JSON string). Format v1 files (no ``plan_pieces``) still load; v2 training refuses them.
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np

from ..errors import UserError, check_choice, check_float, check_int
from . import engine as T
from .expert import DEFAULT_EXPERT_EVAL, EXPERT_EVALS, expert_scores

DATASET_FORMAT = "difftetris-dataset-v2"
"""v2 adds ``plan_pieces``; ``DATASET_FORMATS`` lists every format that loads."""
DATASET_FORMATS = ("difftetris-dataset-v1", DATASET_FORMAT)

MAX_EPISODES = 1_000_000
MAX_STEPS = 10_000_000
MAX_HORIZON = 64
"""Caps of gen-data's integer options (far above any sensible run)."""

VARIANTS = {"loose": (20.0, False), "strict": (10.0, True)}
"""variant -> (top percent of episodes kept, keep only windows that add no hole)."""


class DatasetError(UserError):
    """A teacher dataset that is missing, corrupt, foreign or lacks what is asked of it."""


@dataclass
class GenDataConfig:
    episodes: int = 200
    max_steps: int = 2000
    horizon: int = 8
    variant: str = "loose"
    top_pct: float | None = None
    board_health: bool | None = None
    seed: int = 0
    expert_eval: str = DEFAULT_EXPERT_EVAL
    death_penalty: float = T.DEFAULT_DEATH_PENALTY
    workers: int = 1
    out: str = "data/teacher.npz"

    def validate(self) -> None:
        """One ``OptionError`` per bad option (before any file or run row is written)."""
        check_int("episodes", self.episodes, 1, MAX_EPISODES)
        check_int("max_steps", self.max_steps, 1, MAX_STEPS)
        check_int("horizon", self.horizon, 1, MAX_HORIZON)
        check_int("seed", self.seed, 0)
        check_int("workers", self.workers, 0, 1024)
        check_choice("variant", self.variant, VARIANTS)
        check_choice("expert_eval", self.expert_eval, EXPERT_EVALS)
        check_float("death_penalty", self.death_penalty, 0.0)
        if self.top_pct is not None:
            check_float("top_pct", self.top_pct, 0.0, 100.0, lo_open=True)

    def resolved(self) -> tuple[float, bool]:
        top, health = VARIANTS[self.variant]
        return (self.top_pct if self.top_pct is not None else top,
                self.board_health if self.board_health is not None else health)


def play_teacher_episode(cfg_dict: dict[str, Any], episode: int) -> dict[str, Any]:
    """One expert episode: its boards (as row masks), pieces, actions, hole counts, score."""
    cfg = GenDataConfig(**cfg_dict)
    game = T.TetrisGame(cfg.seed, episode, cfg.max_steps)
    rows, pieces, nexts, actions, holes = [], [], [], [], []
    while not game.done:
        rows.append(game.rows[0].copy())
        pieces.append(game.piece)
        nexts.append(game.next_piece)
        holes.append(int(T.features_rows(game.rows)[0][0]))
        a = expert_scores(game.rows, game.piece, game.next_piece, cfg.expert_eval,
                          cfg.death_penalty).action
        actions.append(a)
        game.step(a)
    holes.append(int(T.features_rows(game.rows)[0][0]))
    return {
        "episode": episode, "rows": np.array(rows, dtype=np.int16).reshape(-1, T.ROWS),
        "pieces": np.array(pieces, np.int8), "next_pieces": np.array(nexts, np.int8),
        "actions": np.array(actions, np.int8), "holes": np.array(holes, np.int16),
        "score": game.score, "steps": game.steps, "termination": game.termination,
    }


def build_windows(ep: dict[str, Any], horizon: int, board_health: bool) -> dict[str, np.ndarray]:
    """All H-step windows of one episode (vectorised over t)."""
    n = len(ep["actions"])
    t = np.arange(n)[:, None] + np.arange(horizon)[None, :]  # (n, H)
    valid = t < n
    tc = np.minimum(t, n - 1)
    actions = np.where(valid, ep["actions"][tc], 0).astype(np.int8)
    plan_pieces = np.where(valid, ep["pieces"][tc], 0).astype(np.int8)
    keep = np.ones(n, dtype=bool)
    if board_health:
        adds_hole = np.diff(ep["holes"].astype(np.int64)) > 0  # (n,) placement t adds a hole
        keep = ~np.any(adds_hole[tc] & valid, axis=1)
    rows = ep["rows"][keep].astype(np.int32)
    return {
        "boards": T.unpack_rows(rows), "pieces": ep["pieces"][keep],
        "next_pieces": ep["next_pieces"][keep], "actions": actions[keep],
        "plan_pieces": plan_pieces[keep],
        "valid": valid[keep], "episode": np.full(int(keep.sum()), ep["episode"], np.int32),
        "step": np.arange(n, dtype=np.int32)[keep],
    }


def select_episodes(results: list[dict[str, Any]], top_pct: float) -> list[dict[str, Any]]:
    """The top ``top_pct`` percent of episodes by score (ties: lower episode index first)."""
    n_keep = max(1, int(round(len(results) * top_pct / 100.0)))
    order = sorted(results, key=lambda r: (-r["score"], r["episode"]))
    return sorted(order[:n_keep], key=lambda r: r["episode"])


def teacher_stats(results: list[dict[str, Any]], max_steps: int) -> dict[str, float]:
    scores = np.array([r["score"] for r in results], dtype=np.float64)
    steps = np.array([r["steps"] for r in results], dtype=np.float64)
    return {
        "episodes": len(results), "mean_score": float(scores.mean()),
        "median_score": float(np.median(scores)), "mean_steps": float(steps.mean()),
        "share_at_cap": float(np.mean([r["termination"] == "max_steps" for r in results])),
        "max_steps": max_steps,
    }


def expert_meta(cfg: GenDataConfig) -> dict[str, Any]:
    """How the teacher searched: the two-piece search, with the expectimax ply over the third
    piece and the tuned weights' sha256 where the ``tetris`` evaluation played."""
    meta: dict[str, Any] = {"search": "two-piece", "evaluation": cfg.expert_eval,
                            "death_penalty": cfg.death_penalty}
    if cfg.expert_eval == "tetris":
        from ..weights import file_sha256
        from .expert import tetris_params, tetris_weights_path

        plans = tetris_params().expectimax_plans
        if plans > 0:
            meta["search"] = f"two-piece + expectimax over the third piece (best {plans} plans)"
        meta["weights_sha256"] = file_sha256(str(tetris_weights_path()))
    return meta


def assemble(cfg: GenDataConfig, results: list[dict[str, Any]]) -> tuple[dict, dict]:
    """Filter episodes and windows; return (arrays, metadata)."""
    top_pct, health = cfg.resolved()
    kept = select_episodes(results, top_pct)
    parts = [build_windows(ep, cfg.horizon, health) for ep in kept]
    arrays = {k: np.concatenate([p[k] for p in parts]) for k in parts[0]}
    meta = {
        "format": DATASET_FORMAT, "config": asdict(cfg), "variant": cfg.variant,
        "top_pct": top_pct, "board_health": health, "horizon": cfg.horizon,
        "expert": expert_meta(cfg),
        "teacher": teacher_stats(results, cfg.max_steps),
        "kept": teacher_stats(kept, cfg.max_steps) | {
            "episode_ids": [int(r["episode"]) for r in kept]},
        "windows": int(len(arrays["actions"])),
    }
    return arrays, meta


def save_dataset(path: str, arrays: dict[str, np.ndarray], meta: dict[str, Any]) -> None:
    with open(path, "wb") as f:
        np.savez_compressed(f, meta=np.array(json.dumps(meta)), **arrays)


def load_dataset(path: str) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
    """Read a dataset written by ``save_dataset``; ``DatasetError`` (one line) on a bad file."""
    try:
        with np.load(path, allow_pickle=False) as z:
            arrays = {k: z[k] for k in z.files if k != "meta"}
            meta = json.loads(str(z["meta"]))
    except FileNotFoundError:
        raise DatasetError(f"dataset {path} does not exist; make one with `difftetris gen-data`") \
            from None
    except Exception as exc:  # zipfile/np errors: corrupt or foreign
        raise DatasetError(f"dataset {path} is not a DiffTetris dataset ({type(exc).__name__})") \
            from None
    need = {"boards", "pieces", "next_pieces", "actions", "valid"}
    if meta.get("format") not in DATASET_FORMATS or not need <= set(arrays):
        raise DatasetError(f"dataset {path} is not a DiffTetris dataset")
    return arrays, meta
