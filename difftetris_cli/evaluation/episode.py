"""One episode: the planner plays the real game and every decision becomes a registry row.

``play_episode`` is the one episode loop of every backend (this process, a local worker
pool, a Ray actor); ``EpisodeWriter`` writes a finished episode (its decisions and its
``episodes`` row) in one transaction, and in one process can also write an unfinished
episode's decisions as it plays (``DECISION_FLUSH_S`` of the local backend).
"""

from __future__ import annotations

import time
from collections.abc import Callable
from typing import Any

import numpy as np

from ..errors import UserError
from ..game import engine as T
from ..planning.base import PlanState
from ..runs.registry import Registry
from .config import EvalConfig


def play_episode(
    planner, cfg: EvalConfig, episode: int, on_decision: Callable[[], None] | None = None,
    on_rows: Callable[[list[dict[str, Any]]], None] | None = None,
) -> tuple[dict[str, Any], list[dict[str, Any]]]:
    """Play one episode; return its ``episodes`` row and ``decisions`` rows (no run_id).

    ``on_decision()`` is called after each decision, ``on_rows(decisions_so_far)`` too.
    """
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
            "plan": None if d.plan is None else d.plan.to_json(),
        })
        if on_decision is not None:
            on_decision()
        if on_rows is not None:
            on_rows(decisions)
    row = {"episode": episode, "seed": cfg.seed, "score": game.score, "lines": game.lines,
           "steps": game.steps, "termination": game.termination}
    return row, decisions



class WorkerDied(UserError):
    """A worker process ended abruptly (killed, out of memory, failed to start)."""



class EpisodeWriter:
    """Writes one run's episodes; in one process, also their decisions as they are made."""

    def __init__(self, registry: Registry, run_id: str, flush_s: float | None):
        self.registry, self.run_id, self.flush_s = registry, run_id, flush_s
        self.written = 0
        self.last = time.monotonic()

    def start(self) -> None:
        self.written, self.last = 0, time.monotonic()

    def partial(self, decisions: list[dict[str, Any]]) -> None:
        if self.flush_s is None or time.monotonic() - self.last < self.flush_s:
            return
        rows = [{"run_id": self.run_id, **d} for d in decisions[self.written:]]
        self.registry.write_decisions(rows)
        self.written = len(decisions)
        self.last = time.monotonic()

    def finish(self, row: dict[str, Any], decisions: list[dict[str, Any]]) -> dict[str, Any]:
        row = {"run_id": self.run_id, **row}
        rows = [{"run_id": self.run_id, **d} for d in decisions]
        self.registry.write_episode(row, rows, already_written=self.written)
        self.written = 0
        return row
