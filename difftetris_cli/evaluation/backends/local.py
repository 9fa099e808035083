"""The local backend: episodes played in this process, or in a pool of worker processes.

Each worker builds its own planner from the run's config (``build_planner``) and plays
whole episodes; the parent is the only writer. Torch runs ``threads`` threads per process,
and the BLAS/OpenMP pools of the workers get the same limit.
"""

from __future__ import annotations

import contextlib
import os
import signal
from collections.abc import Iterable, Iterator
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
from concurrent.futures.process import BrokenProcessPool
from typing import Any

from ...runs.registry import Registry
from ...runs.workers import resolve_workers
from ..config import EvalConfig, build_planner
from ..episode import EpisodeWriter, WorkerDied, play_episode

DECISION_FLUSH_S: float | None = None
"""If set, one process also writes an unfinished episode's decisions this often (seconds)."""
THREAD_ENV = ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS")


_WORKER_PLANNER = None
_WORKER_CFG: EvalConfig | None = None
_PARENT_PID: int | None = None


def _worker_init(cfg_dict: dict[str, Any], threads: int) -> None:
    global _WORKER_PLANNER, _WORKER_CFG, _PARENT_PID
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # the parent handles Ctrl-C
    _PARENT_PID = os.getppid()
    import torch

    torch.set_num_threads(max(1, threads))
    _WORKER_CFG = EvalConfig.from_dict(cfg_dict)
    _WORKER_PLANNER = build_planner(_WORKER_CFG)


def _exit_if_orphaned() -> None:
    """A worker whose parent died (SIGKILL) stops at its next decision, not at episode end."""
    if _PARENT_PID is not None and os.getppid() != _PARENT_PID:
        os._exit(1)


def _worker_play(episode: int):
    return play_episode(_WORKER_PLANNER, _WORKER_CFG, episode, _exit_if_orphaned)


@contextlib.contextmanager
def _thread_env(threads: int) -> Iterator[None]:
    """Cap the OpenMP/BLAS pools of processes started inside (unless the user set them)."""
    saved = {k: os.environ.get(k) for k in THREAD_ENV}
    for k in THREAD_ENV:
        os.environ.setdefault(k, str(max(1, threads)))
    try:
        yield
    finally:
        for k, v in saved.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v


def _stop_pool(pool: ProcessPoolExecutor) -> None:
    """Stop at once: cancel queued episodes and end the running ones (they are replayed)."""
    procs = list((getattr(pool, "_processes", None) or {}).values())
    pool.shutdown(wait=False, cancel_futures=True)
    for proc in procs:
        with contextlib.suppress(Exception):
            proc.terminate()
    for proc in procs:
        with contextlib.suppress(Exception):
            proc.join(5)


def run_episodes_local(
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

    def record(writer: EpisodeWriter, row: dict[str, Any],
               decisions: list[dict[str, Any]]) -> None:
        nonlocal total_decisions
        row = writer.finish(row, decisions)
        total_decisions += len(decisions)
        if progress is not None:
            progress.episode_done(row, len(decisions), parallel=workers > 1)

    if workers <= 1:
        torch.set_num_threads(max(1, cfg.threads))
        planner = planner if planner is not None else build_planner(cfg)
        tick = progress.decision if progress is not None else None
        writer = EpisodeWriter(registry, run_id, DECISION_FLUSH_S)
        for ep in todo:
            writer.start()
            record(writer, *play_episode(planner, cfg, ep, tick, writer.partial))
        return total_decisions

    import multiprocessing as mp

    writer = EpisodeWriter(registry, run_id, None)  # workers hand over whole episodes
    ctx = mp.get_context("spawn")
    with _thread_env(cfg.threads):
        pool = ProcessPoolExecutor(workers, mp_context=ctx, initializer=_worker_init,
                                   initargs=(cfg.to_dict(), cfg.threads))
        try:
            pending = {pool.submit(_worker_play, ep) for ep in todo}
            while pending:
                done, pending = wait(pending, return_when=FIRST_COMPLETED)
                for fut in done:
                    record(writer, *fut.result())
        except BrokenProcessPool:
            _stop_pool(pool)
            raise WorkerDied("a worker process died (killed, out of memory, or it could not "
                             "start)") from None
        except BaseException:
            _stop_pool(pool)
            raise
        pool.shutdown(wait=True)
    return total_decisions
