"""The evaluation runner: ``evaluate`` (validate, register or resume, play) and the
episodes -> registry rows machinery, in one process or several.

``eval``: validate everything first, then register (or resume) a run and play it.

Nothing is written to the registry until every option is checked and every checkpoint
is loaded: a bad input is one ``UserError`` (one line, exit 2) and leaves no run row.

Resuming (``--resume RUN_ID``) takes every decision option from the run's stored config
(only ``--workers``, ``--threads``, ``--backend`` and ``--address`` are taken from the
command line) and insists on the very checkpoints the run started with, by sha256:

* the recorded path (or ``--denoiser``/``--dqn`` if given) must hold a file with the
  recorded sha256; a different file there is refused, naming both digests;
* if the recorded file is gone but the shipped checkpoint has the recorded sha256 (the
  package was reinstalled elsewhere), the run continues with it after a one-line
  warning on stderr;
* a shipped checkpoint whose sha256 differs from the recorded one is the same refusal,
  with a message that says it is the shipped file that changed: a warning and carrying
  on would mix two models in one run, so no run ever continues on a changed checkpoint.

A run is claimed by the process playing it (``Registry.claim_run``): resuming a run that a
live process still plays is refused, while a run left ``running`` by a killed process
is taken over. Ctrl-C and SIGTERM end with one ``Error: interrupted ...`` line naming
the resume command, and exit status 130.


Each episode's generators derive from ``(seed, episode)`` alone, so an episode
gives the same records whichever process plays it, and a resumed run replays
exactly the episodes it had not finished. Workers only compute; the parent is
the one writer, and writes each episode (its decisions and its ``episodes``
row) in one transaction when it ends, so a killed process keeps every finished
episode and leaves no half episode behind. (``DECISION_FLUSH_S``, off by
default, makes a single process also write an unfinished episode's decisions as
it plays; a resume discards such rows and replays the episode.)

Torch runs ``threads`` threads per process (default 1), so ``--workers N`` uses
N x threads cores; the BLAS/OpenMP pools of the workers get the same limit.
"""

from __future__ import annotations

import contextlib
import sys
from collections.abc import Iterable
from typing import Any

import numpy as np

from ..errors import UserError
from ..runs.lifecycle import run_lifecycle
from ..runs.progress import EvalProgress, make_progress
from ..runs.registry import Registry, check_db_path
from ..runs.workers import available_cores, resolve_workers
from .backends.local import run_episodes_local
from .config import EvalConfig, build_planner, resolve_checkpoints, resume_config, validate, warn
from .episode import WorkerDied


def run_episodes(cfg: EvalConfig, registry: Registry, run_id: str, episodes: Iterable[int],
                 progress=None, planner=None) -> int:
    """Play ``episodes`` on the run's backend, each written to the registry as it finishes
    (by this process, the only writer). Returns the number of decisions."""
    if cfg.backend == "ray":
        from .backends.ray import run_episodes_ray

        return run_episodes_ray(cfg, registry, run_id, list(episodes), progress)
    return run_episodes_local(cfg, registry, run_id, episodes, progress, planner)


def execute_run(cfg: EvalConfig, registry: Registry, run_id: str, progress=None,
                planner=None) -> dict[str, Any]:
    """Play every unfinished episode of ``run_id``, inside the run lifecycle that ``_play``
    holds from the moment the run is registered (or claimed, on a resume).

    Ctrl-C and SIGTERM mark the run ``interrupted``, an exception ``failed``;
    finished episodes are already in the registry either way, and the decisions of
    the unfinished ones are removed (a SIGKILL leaves them; the resume removes them).
    """
    registry.discard_partial(run_id)
    done = registry.finished_episodes(run_id)
    todo = [ep for ep in range(cfg.episodes) if ep not in done]
    registry.set_status(run_id, "running")
    if progress is not None:
        progress.progress.update(progress.task, completed=len(done))
    n = run_episodes(cfg, registry, run_id, todo, progress, planner)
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
        "pct_at_cap": float(100 * np.mean([r["termination"] == "max_steps" for r in rows]))
        if len(rows) else 0.0,
        "ms_per_decision": float(lat["ms"] or 0.0), "mask_pct": 100 * float(lat["mask"] or 0.0),
    }


# ---------------------------------------------------------------------------- eval
def evaluate(cfg: EvalConfig, db: str, resume: str | None = None) -> dict[str, Any]:
    """Validate, register (or resume) and play an eval run; return its summary."""
    check_db_path(db)
    validate(cfg)
    if resume is not None:
        with Registry(db, create=False) as registry:
            cfg = resume_config(registry, resume, cfg)
            planner = build_planner(cfg)  # every checkpoint loads before anything is written
            _reach_backend(cfg)
            return _play(cfg, registry, planner, db, resume)
    resolve_checkpoints(cfg)
    planner = build_planner(cfg)  # loads and checks every checkpoint before any write
    _reach_backend(cfg)  # an unreachable cluster is refused before the registry opens
    with Registry(db) as registry:
        return _play(cfg, registry, planner, db, None)


def _play(cfg: EvalConfig, registry: Registry, planner: Any, db: str,
          resume: str | None) -> dict[str, Any]:
    """Register a new run (``resume`` None) or claim run ``resume``, play it, summarize it.

    The run lifecycle begins with the registration (or the claim): a Ctrl-C or SIGTERM
    anywhere after the run's row exists marks it ``interrupted``, never leaves it
    ``running``."""
    run_id = None

    def claim(run: str) -> None:
        elsewhere = registry.claim_run(run)
        if elsewhere is not None:
            warn(f"run {run} was last played by process {elsewhere.get('pid')} on host "
                 f"{elsewhere.get('host')}; make sure it has stopped")

    def register() -> str:
        nonlocal run_id
        if resume is not None:
            # refused here, before any write, if a live process still plays the run (a
            # refusal marks nothing: the run is the other process's)
            claim(resume)
            run_id = resume
        else:
            run_id = registry.start_run("eval", cfg.to_dict(), cfg.label, cfg.hash_dict())
        return run_id

    try:
        with run_lifecycle(registry, register,
                           on_stop=lambda: registry.discard_partial(run_id)):
            if resume is None:
                claim(run_id)
            _warn_oversubscribed(cfg)
            print(f"eval run {run_id} ({'resumed' if resume else 'new'}) -> {db}",
                  file=sys.stderr)
            with make_progress() as progress:
                bar = EvalProgress(progress, cfg.episodes, cfg.max_steps,
                                   description=cfg.label or cfg.planner)
                # with several workers, each builds its own planner
                one = cfg.backend == "local" and resolve_workers(cfg.workers) == 1
                execute_run(cfg, registry, run_id, bar, planner if one else None)
    except KeyboardInterrupt:  # Ctrl-C or SIGTERM (the lifecycle marked the run)
        if run_id is None:  # before the run was registered: there is none to name
            raise
        done = len(registry.finished_episodes(run_id))
        print(f"Error: interrupted; run {run_id}{_marked(registry, run_id)} has {done} of "
              f"{cfg.episodes} episodes recorded; continue with "
              f"`{_resume_command(cfg, run_id, db)}`", file=sys.stderr)
        # SystemExit, not KeyboardInterrupt: typer turns the latter into a return
        # value that the entry point would drop, ending with exit status 0.
        raise SystemExit(130) from None
    except WorkerDied as exc:
        done = len(registry.finished_episodes(run_id))
        raise UserError(f"{exc}; run {run_id}{_marked(registry, run_id)} has {done} of "
                        f"{cfg.episodes} episodes recorded; continue with "
                        f"`{_resume_command(cfg, run_id, db)}`") from None
    finally:
        if run_id is not None:
            with contextlib.suppress(Exception):  # a stale claim of a dead pid is harmless
                registry.release_run(run_id)
    return summarize_run(registry, run_id)


def _marked(registry: Registry, run_id: str) -> str:
    """`` (marked STATUS)``, the run's status as the registry holds it now, or nothing
    where it cannot be read: an error line never claims a status the run does not have."""
    with contextlib.suppress(Exception):
        status = (registry.get_run(run_id) or {}).get("status")
        if status:
            return f" (marked '{status}')"
    return ""


def _resume_command(cfg: EvalConfig, run_id: str, db: str) -> str:
    """The command that finishes ``run_id`` on the backend it was playing on."""
    where = "" if cfg.backend == "local" else f" --backend {cfg.backend}"
    if cfg.address is not None:
        where += f" --address {cfg.address}"
    return f"difftetris eval --resume {run_id} --db {db}{where}"


def _reach_backend(cfg: EvalConfig) -> None:
    """Connect to the execution backend before any write (``ray``: the cluster, its CPUs);
    a missing extra or an unreachable cluster (named by ``--address``, ``$RAY_ADDRESS``
    or the address file of a local ``ray start``) is one ``UserError``."""
    if cfg.backend == "ray":
        from .backends.ray import connect

        connect(cfg)


def _warn_oversubscribed(cfg: EvalConfig) -> None:
    if cfg.backend != "local":  # the Ray backend sizes its workers to the cluster's CPUs
        return
    workers, cores = resolve_workers(cfg.workers), available_cores()
    if cfg.episodes > 1 and workers * cfg.threads > cores:
        warn(f"--workers {workers} x --threads {cfg.threads} exceeds the {cores} available "
             "cores; processes will compete for them")
