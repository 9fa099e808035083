"""The evaluation runner: episodes -> registry rows, in one process or several.

Each episode's generators derive from ``(seed, episode)`` alone, so an episode
gives the same records whichever process plays it, and a resumed run replays
exactly the episodes it had not finished. Workers only compute; the parent is
the one writer, and writes each episode in one transaction.
"""

from __future__ import annotations

import os
import signal
from collections.abc import Callable, Iterable
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
from dataclasses import asdict, dataclass, field, fields
from typing import Any

import numpy as np

from . import tetris as T
from .planner import PlanState
from .registry import Registry

PLANNERS = ("diffusion", "expert", "dqn")
CONSTRAINTS = ("none", "mask")
RERANKS = ("heuristic", "dqn", "hybrid")
EXECUTION_ONLY = ("workers", "threads", "label")
"""Options that never change a decision: kept in the config, left out of its hash."""


@dataclass
class EvalConfig:
    """Every option of ``difftetris eval`` (the registry stores it whole)."""

    planner: str = "diffusion"
    episodes: int = 5
    seed: int = 0
    max_steps: int = 2000
    K: int = 64
    H: int = 4
    S: int = 8
    tau: float = 1.0
    constraint: str = "mask"
    rerank: str = "heuristic"
    alpha: float = 0.05
    death_penalty: float = T.DEFAULT_DEATH_PENALTY
    oracle_pieces: bool = False
    expert_eval: str = "heuristic"
    denoiser: str | None = None
    denoiser_sha256: str | None = None
    dqn: str | None = None
    dqn_sha256: str | None = None
    label: str | None = None
    workers: int = 1
    threads: int = 1
    extra: dict[str, Any] = field(default_factory=dict)

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    def hash_dict(self) -> dict[str, Any]:
        d = self.to_dict()
        for k in EXECUTION_ONLY:
            d.pop(k, None)
        return d

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> EvalConfig:
        names = {f.name for f in fields(cls)}
        return cls(**{k: v for k, v in d.items() if k in names})


def build_planner(cfg: EvalConfig):
    """The planner an eval config describes (checkpoints are loaded here)."""
    from .planner import ExpertPlanner

    if cfg.planner == "expert":
        return ExpertPlanner(cfg.expert_eval, cfg.death_penalty)
    if cfg.planner == "diffusion":
        from .diffusion import DiffusionPlanner

        return DiffusionPlanner.from_config(cfg)
    if cfg.planner == "dqn":
        from .dqn import DQNPlanner

        return DQNPlanner.from_config(cfg)
    raise ValueError(f"unknown planner {cfg.planner!r}")


def play_episode(
    planner, cfg: EvalConfig, episode: int, on_decision: Callable[[], None] | None = None
) -> tuple[dict[str, Any], list[dict[str, Any]]]:
    """Play one episode; return its ``episodes`` row and ``decisions`` rows (no run_id)."""
    game = T.TetrisGame(cfg.seed, episode, cfg.max_steps)
    planner.start_episode(cfg.seed, episode)
    decisions: list[dict[str, Any]] = []
    while not game.done:
        state = PlanState(game.rows.copy(), game.piece, game.next_piece,
                          game.rng if cfg.oracle_pieces else None)
        board = T.pack_board_bytes(game.board)
        d = planner.plan(state)
        step = game.steps
        piece, next_piece = game.piece, game.next_piece
        result = game.step(int(d.action))
        decisions.append({
            "episode": episode, "step": step, "piece": piece, "next_piece": next_piece,
            "board": board, "action": int(d.action), "chosen": int(d.chosen),
            "n_usable": int(d.n_usable), "masked_fraction": float(d.masked_fraction),
            "rollout_scores": np.asarray(d.rollout_scores, dtype="<f4").tobytes(),
            "dqn_values": (None if d.dqn_values is None
                           else np.asarray(d.dqn_values, dtype="<f4").tobytes()),
            "regret": float(d.regret), "latency_ms": float(d.latency_ms),
            "lines": int(result.lines), "points": int(result.points),
        })
        if on_decision is not None:
            on_decision()
    row = {"episode": episode, "seed": cfg.seed, "score": game.score, "lines": game.lines,
           "steps": game.steps, "termination": game.termination}
    return row, decisions


# ---------------------------------------------------------------------------- workers
_WORKER_PLANNER = None
_WORKER_CFG: EvalConfig | None = None


def _worker_init(cfg_dict: dict[str, Any], threads: int) -> None:
    global _WORKER_PLANNER, _WORKER_CFG
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # the parent handles Ctrl-C
    import torch

    torch.set_num_threads(max(1, threads))
    _WORKER_CFG = EvalConfig.from_dict(cfg_dict)
    _WORKER_PLANNER = build_planner(_WORKER_CFG)


def _worker_play(episode: int):
    return play_episode(_WORKER_PLANNER, _WORKER_CFG, episode)


def resolve_workers(workers: int) -> int:
    return (os.cpu_count() or 1) if workers == 0 else workers


def run_episodes(
    cfg: EvalConfig,
    registry: Registry,
    run_id: str,
    episodes: Iterable[int],
    progress=None,
    planner=None,
) -> int:
    """Play ``episodes`` and write each to the registry as it finishes. Returns decisions."""
    import torch

    todo = list(episodes)
    workers = min(resolve_workers(cfg.workers), max(1, len(todo)))
    total_decisions = 0

    def record(row: dict[str, Any], decisions: list[dict[str, Any]]) -> None:
        nonlocal total_decisions
        row = {"run_id": run_id, **row}
        for d in decisions:
            d["run_id"] = run_id
        registry.write_episode(row, decisions)
        total_decisions += len(decisions)
        if progress is not None:
            progress.episode_done(row, len(decisions), parallel=workers > 1)

    if workers <= 1:
        torch.set_num_threads(max(1, cfg.threads))
        planner = planner if planner is not None else build_planner(cfg)
        tick = progress.decision if progress is not None else None
        for ep in todo:
            record(*play_episode(planner, cfg, ep, tick))
        return total_decisions

    import multiprocessing as mp

    ctx = mp.get_context("spawn")
    with ProcessPoolExecutor(workers, mp_context=ctx, initializer=_worker_init,
                             initargs=(cfg.to_dict(), cfg.threads)) as pool:
        pending = {pool.submit(_worker_play, ep) for ep in todo}
        try:
            while pending:
                done, pending = wait(pending, return_when=FIRST_COMPLETED)
                for fut in done:
                    record(*fut.result())
        except BaseException:
            for fut in pending:
                fut.cancel()
            pool.shutdown(wait=False, cancel_futures=True)
            raise
    return total_decisions


class _Terminated(BaseException):
    """SIGTERM, raised in the main thread so the run is marked interrupted."""


def _raise_terminated(signum, frame):  # pragma: no cover - signal handler
    raise _Terminated()


def execute_run(cfg: EvalConfig, registry: Registry, run_id: str, progress=None,
                planner=None) -> dict[str, Any]:
    """Play every unfinished episode of ``run_id``; keep the run's status true.

    Ctrl-C and SIGTERM mark the run ``interrupted``, an exception ``failed``;
    finished episodes are already in the registry either way.
    """
    registry.discard_partial(run_id)
    done = registry.finished_episodes(run_id)
    todo = [ep for ep in range(cfg.episodes) if ep not in done]
    previous = signal.signal(signal.SIGTERM, _raise_terminated)
    registry.set_status(run_id, "running")
    try:
        if progress is not None:
            progress.progress.update(progress.task, completed=len(done))
        n = run_episodes(cfg, registry, run_id, todo, progress, planner)
    except (KeyboardInterrupt, _Terminated):
        registry.set_status(run_id, "interrupted")
        raise KeyboardInterrupt from None
    except BaseException as exc:
        registry.set_status(run_id, "failed", error=f"{type(exc).__name__}: {exc}")
        raise
    finally:
        signal.signal(signal.SIGTERM, previous)
    registry.set_status(run_id, "complete")
    return {"run_id": run_id, "played": len(todo), "decisions": n}


def summarize_run(registry: Registry, run_id: str) -> dict[str, Any]:
    rows = list(registry.db.query(
        "SELECT score, steps, termination FROM episodes WHERE run_id = ?", [run_id]))
    scores = np.array([r["score"] for r in rows], dtype=np.float64)
    steps = np.array([r["steps"] for r in rows], dtype=np.float64)
    lat = list(registry.db.query(
        "SELECT AVG(latency_ms) AS ms, AVG(masked_fraction) AS mask FROM decisions "
        "WHERE run_id = ?", [run_id]))[0]
    return {
        "run_id": run_id, "episodes": len(rows),
        "mean_score": float(scores.mean()) if len(rows) else 0.0,
        "median_score": float(np.median(scores)) if len(rows) else 0.0,
        "mean_steps": float(steps.mean()) if len(rows) else 0.0,
        "pct_pos": float(100 * np.mean(scores > 0)) if len(rows) else 0.0,
        "at_cap": int(sum(r["termination"] == "max_steps" for r in rows)),
        "ms_per_decision": float(lat["ms"] or 0.0), "mask_pct": 100 * float(lat["mask"] or 0.0),
    }
