"""``eval``: validate everything first, then register (or resume) a run and play it."""

from __future__ import annotations

import json
from typing import Any

from .errors import UserError
from .progress import EvalProgress, make_progress
from .registry import Registry, check_db_path, sha256_file
from .runner import (
    CONSTRAINTS,
    PLANNERS,
    RERANKS,
    EvalConfig,
    build_planner,
    execute_run,
    summarize_run,
)


def validate(cfg: EvalConfig) -> None:
    """Every check that needs no file: one clear message per bad option."""
    for name, value in (("--episodes", cfg.episodes), ("--max-steps", cfg.max_steps),
                        ("--K", cfg.K), ("--H", cfg.H), ("--S", cfg.S)):
        if value <= 0:
            raise UserError(f"{name} must be a positive integer (got {value})")
    for name, value, choices in (("--planner", cfg.planner, PLANNERS),
                                 ("--constraint", cfg.constraint, CONSTRAINTS),
                                 ("--rerank", cfg.rerank, RERANKS),
                                 ("--expert-eval", cfg.expert_eval, ("heuristic", "eltetris"))):
        if value not in choices:
            raise UserError(f"{name} must be one of {', '.join(choices)} (got {value!r})")
    if not cfg.tau > 0:
        raise UserError(f"--tau must be > 0 (got {cfg.tau})")
    if cfg.workers < 0:
        raise UserError("--workers must be >= 0 (0 = all cores)")
    if cfg.threads <= 0:
        raise UserError("--threads must be a positive integer")


def resolve_checkpoints(cfg: EvalConfig) -> None:
    """Fill in default checkpoint paths and their sha256 (loading them validates them)."""
    from . import weights

    needs_denoiser = cfg.planner == "diffusion"
    needs_dqn = cfg.planner == "dqn" or (cfg.planner == "diffusion" and cfg.rerank != "heuristic")
    if needs_denoiser:
        cfg.denoiser = cfg.denoiser or weights.default_denoiser_path()
        cfg.denoiser_sha256 = sha256_file(cfg.denoiser) if _exists(cfg.denoiser, "denoiser") \
            else None
    else:
        cfg.denoiser, cfg.denoiser_sha256 = None, None
    if needs_dqn:
        cfg.dqn = cfg.dqn or weights.default_dqn_path()
        cfg.dqn_sha256 = sha256_file(cfg.dqn) if _exists(cfg.dqn, "critic") else None
    else:
        cfg.dqn, cfg.dqn_sha256 = None, None


def _exists(path: str, what: str) -> bool:
    from pathlib import Path

    p = Path(path)
    if not p.is_file():
        raise UserError(f"{what} checkpoint {path} does not exist")
    return True


def evaluate(cfg: EvalConfig, db: str, resume: str | None = None) -> dict[str, Any]:
    check_db_path(db)
    if resume is not None:
        registry = Registry(db, create=False)
        row = registry.get_run(resume)
        if row is None or row["command"] != "eval":
            raise UserError(f"no eval run with id {resume!r} in {db}")
        if row["status"] == "complete":
            raise UserError(f"run {resume} is already complete; nothing to resume")
        stored = EvalConfig.from_dict(json.loads(row["config"]))
        stored.workers, stored.threads = cfg.workers, cfg.threads
        for path, digest, what in ((stored.denoiser, stored.denoiser_sha256, "denoiser"),
                                   (stored.dqn, stored.dqn_sha256, "critic")):
            if path is None:
                continue
            _exists(path, what)
            now = sha256_file(path)
            if now != digest:
                raise UserError(f"{what} checkpoint {path} changed since run {resume} started "
                                f"(sha256 {now[:12]} != {digest[:12]}); refusing to resume")
        cfg = stored
        validate(cfg)
        planner = build_planner(cfg) if cfg.workers == 1 else None
        run_id = resume
    else:
        validate(cfg)
        resolve_checkpoints(cfg)
        planner = build_planner(cfg)  # loads and checks every checkpoint before writing
        if cfg.workers != 1:
            planner = None
        registry = Registry(db)
        run_id = registry.start_run("eval", cfg.to_dict(), cfg.label, cfg.hash_dict())
    with make_progress() as progress:
        bar = EvalProgress(progress, cfg.episodes, cfg.max_steps,
                           description=cfg.label or cfg.planner)
        execute_run(cfg, registry, run_id, bar, planner)
    return summarize_run(registry, run_id)
