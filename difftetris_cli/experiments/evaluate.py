"""``eval``: validate everything first, then register (or resume) a run and play it.

Nothing is written to the registry until every option is checked and every checkpoint
is loaded: a bad input is one ``UserError`` (one line, exit 2) and leaves no run row.

Resuming (``--resume RUN_ID``) takes every decision option from the run's stored config
(only ``--workers`` and ``--threads`` are taken from the command line) and insists on the
very checkpoints the run started with, by sha256:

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
"""

from __future__ import annotations

import contextlib
import json
import sys
from dataclasses import fields
from pathlib import Path
from typing import Any

from ..errors import UserError
from ..experiments.progress import EvalProgress, make_progress
from ..experiments.registry import Registry, check_db_path, sha256_file
from ..experiments.runner import (
    CONSTRAINTS,
    PLANNERS,
    RERANKS,
    EvalConfig,
    WorkerDied,
    available_cores,
    build_planner,
    execute_run,
    resolve_workers,
    summarize_run,
)

HINTS = {
    "denoiser": "train one with `difftetris train-denoiser` or pass --denoiser PATH",
    "critic": "train one with `difftetris train-dqn` or pass --dqn PATH",
}
RESUME_KEEPS = ("denoiser_sha256", "dqn_sha256", "dataset_sha256", "extra")
"""Config entries no command-line option sets (never reported as ignored on resume)."""


def warn(message: str) -> None:
    print(f"Warning: {message}", file=sys.stderr)


def validate(cfg: EvalConfig) -> None:
    """Every check that needs no file: one clear message per bad option."""
    for name, value in (("--episodes", cfg.episodes), ("--max-steps", cfg.max_steps),
                        ("--K", cfg.K), ("--H", cfg.H), ("--S", cfg.S)):
        if value <= 0:
            raise UserError(f"{name} must be a positive integer (got {value})")
    if cfg.seed < 0:
        raise UserError(f"--seed must be >= 0 (got {cfg.seed})")
    for name, value, choices in (("--planner", cfg.planner, PLANNERS),
                                 ("--constraint", cfg.constraint, CONSTRAINTS),
                                 ("--rerank", cfg.rerank, RERANKS),
                                 ("--expert-eval", cfg.expert_eval, ("heuristic", "eltetris")),
                                 ("--precision", cfg.precision, ("fp32", "bf16"))):
        if value not in choices:
            raise UserError(f"{name} must be one of {', '.join(choices)} (got {value!r})")
    if not cfg.tau > 0:
        raise UserError(f"--tau must be > 0 (got {cfg.tau})")
    if cfg.workers < 0:
        raise UserError("--workers must be >= 0 (0 = all cores)")
    if cfg.threads <= 0:
        raise UserError("--threads must be a positive integer")


def needs(cfg: EvalConfig) -> tuple[bool, bool]:
    """(needs a denoiser, needs a critic) for this config."""
    needs_denoiser = cfg.planner == "diffusion"
    needs_dqn = cfg.planner == "dqn" or (cfg.planner == "diffusion" and cfg.rerank != "heuristic")
    return needs_denoiser, needs_dqn


def resolve_checkpoints(cfg: EvalConfig) -> None:
    """Fill in default checkpoint paths, their sha256 and the denoiser's dataset sha256.

    Only existence and the header are checked here; ``build_planner`` loads the files.
    """
    from .. import weights

    needs_denoiser, needs_dqn = needs(cfg)
    cfg.dataset_sha256 = None
    if needs_denoiser:
        cfg.denoiser = cfg.denoiser or weights.default_denoiser_path()
        _exists(cfg.denoiser, "denoiser")
        cfg.denoiser_sha256 = sha256_file(cfg.denoiser)
        cfg.dataset_sha256 = _dataset_sha256(cfg.denoiser)
    else:
        cfg.denoiser, cfg.denoiser_sha256 = None, None
    if needs_dqn:
        cfg.dqn = cfg.dqn or weights.default_dqn_path()
        _exists(cfg.dqn, "critic")
        cfg.dqn_sha256 = sha256_file(cfg.dqn)
    else:
        cfg.dqn, cfg.dqn_sha256 = None, None


def _dataset_sha256(path: str) -> str | None:
    from ..planning.denoiser import read_metadata

    return read_metadata(path).get("dataset_sha256") or None


def _exists(path: str, what: str) -> bool:
    p = Path(path)
    if p.is_dir():
        raise UserError(f"{what} checkpoint {path} is a directory, not a checkpoint file")
    if not p.is_file():
        raise UserError(f"{what} checkpoint {path} does not exist ({HINTS[what]})")
    return True


def _resume_checkpoint(run_id: str, what: str, recorded: str, digest: str | None,
                       given: str | None, shipped: str) -> str:
    """The path to use for a resumed run's checkpoint (same sha256 as recorded), or refuse."""
    short = (digest or "none")[:12]
    if given is not None:
        _exists(given, what)
        now = sha256_file(given)
        if now != digest:
            raise UserError(f"{what} checkpoint {given} (sha256 {now[:12]}) is not the one run "
                            f"{run_id} used (sha256 {short}); refusing to resume")
        return given
    is_shipped = Path(recorded).resolve() == Path(shipped).resolve()
    if Path(recorded).is_file():
        now = sha256_file(recorded)
        if now == digest:
            return recorded
        which = "the shipped " if is_shipped else ""
        raise UserError(f"{which}{what} checkpoint {recorded} changed since run {run_id} "
                        f"started (sha256 {now[:12]}, the run used {short}); refusing to resume "
                        "(restore that file, pass a copy of it, or start a new run)")
    if not is_shipped and Path(shipped).is_file() and sha256_file(shipped) == digest:
        warn(f"{what} checkpoint {recorded} of run {run_id} is gone; continuing with the "
             f"shipped {shipped}, which has the same sha256 {short}")
        return shipped
    flag = "--denoiser" if what == "denoiser" else "--dqn"
    raise UserError(f"{what} checkpoint {recorded} used by run {run_id} no longer exists; "
                    f"pass {flag} PATH to a copy with sha256 {short}")


def _ignored_options(given: EvalConfig, stored: EvalConfig) -> list[str]:
    """Decision options set on the command line (not defaults) that the resume overrides."""
    default = EvalConfig()
    out = []
    for f in fields(EvalConfig):
        if f.name in ("workers", "threads", "denoiser", "dqn") or f.name in RESUME_KEEPS:
            continue
        value = getattr(given, f.name)
        if value != getattr(default, f.name) and value != getattr(stored, f.name):
            out.append(f"--{f.name.replace('_', '-')}")
    return out


def _resume_config(registry: Registry, run_id: str, given: EvalConfig) -> EvalConfig:
    from .. import weights

    row = registry.get_run(run_id)
    if row is None:
        raise UserError(f"no eval run with id {run_id!r} in {registry.path}")
    if row["command"] != "eval":
        raise UserError(f"run {run_id} is a {row['command']} run, not an eval run; "
                        "nothing to resume")
    if row["status"] == "complete":
        raise UserError(f"run {run_id} is already complete; nothing to resume")
    try:
        stored = EvalConfig.from_dict(json.loads(row["config"]))
    except (TypeError, ValueError):
        raise UserError(f"run {run_id} has an unreadable config; start a new run") from None
    validate(stored)
    needs_denoiser, needs_dqn = needs(stored)
    if needs_denoiser:
        stored.denoiser = _resume_checkpoint(run_id, "denoiser", stored.denoiser or "",
                                             stored.denoiser_sha256, given.denoiser,
                                             weights.default_denoiser_path())
    if needs_dqn:
        stored.dqn = _resume_checkpoint(run_id, "critic", stored.dqn or "", stored.dqn_sha256,
                                        given.dqn, weights.default_dqn_path())
    ignored = _ignored_options(given, stored)
    if ignored:
        warn(f"--resume continues run {run_id} with its recorded options; ignoring "
             f"{', '.join(ignored)}")
    stored.workers, stored.threads = given.workers, given.threads
    validate(stored)
    return stored


def evaluate(cfg: EvalConfig, db: str, resume: str | None = None) -> dict[str, Any]:
    """Validate, register (or resume) and play an eval run; return its summary."""
    check_db_path(db)
    validate(cfg)
    if resume is not None:
        registry = Registry(db, create=False)
        try:
            cfg = _resume_config(registry, resume, cfg)
            planner = build_planner(cfg)  # every checkpoint loads before anything is written
        except BaseException:
            registry.close()
            raise
        run_id = resume
    else:
        resolve_checkpoints(cfg)
        planner = build_planner(cfg)  # loads and checks every checkpoint before any write
        registry = Registry(db)
        run_id = None
    try:
        if run_id is None:
            run_id = registry.start_run("eval", cfg.to_dict(), cfg.label, cfg.hash_dict())
        # a resume refuses here, before any write, if a live process still plays the run
        elsewhere = registry.claim_run(run_id)
        if elsewhere is not None:
            warn(f"run {run_id} was last played by process {elsewhere.get('pid')} on host "
                 f"{elsewhere.get('host')}; make sure it has stopped")
        _warn_oversubscribed(cfg)
        print(f"eval run {run_id} ({'resumed' if resume else 'new'}) -> {db}", file=sys.stderr)
        try:
            with make_progress() as progress:
                bar = EvalProgress(progress, cfg.episodes, cfg.max_steps,
                                   description=cfg.label or cfg.planner)
                # with several workers, each builds its own planner
                one = resolve_workers(cfg.workers) == 1
                execute_run(cfg, registry, run_id, bar, planner if one else None)
        except KeyboardInterrupt:  # Ctrl-C or SIGTERM: the run is marked interrupted
            done = len(registry.finished_episodes(run_id))
            print(f"Error: interrupted; run {run_id} has {done} of {cfg.episodes} episodes "
                  f"recorded; continue with `difftetris eval --resume {run_id} --db {db}`",
                  file=sys.stderr)
            # SystemExit, not KeyboardInterrupt: typer turns the latter into a return
            # value that the entry point would drop, ending with exit status 0.
            raise SystemExit(130) from None
        except WorkerDied as exc:
            done = len(registry.finished_episodes(run_id))
            raise UserError(f"{exc}; run {run_id} is marked failed with {done} of "
                            f"{cfg.episodes} episodes recorded; continue with "
                            f"`difftetris eval --resume {run_id} --db {db}`") from None
        finally:
            with contextlib.suppress(Exception):  # a stale claim of a dead pid is harmless
                registry.release_run(run_id)
        return summarize_run(registry, run_id)
    finally:
        registry.close()


def _warn_oversubscribed(cfg: EvalConfig) -> None:
    workers, cores = resolve_workers(cfg.workers), available_cores()
    if cfg.episodes > 1 and workers * cfg.threads > cores:
        warn(f"--workers {workers} x --threads {cfg.threads} exceeds the {cores} available "
             "cores; processes will compete for them")
