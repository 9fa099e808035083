"""The evaluation config's one home: its fields, validation, hash, checkpoints and resume.

``EvalConfig`` is every option of ``difftetris eval`` (the registry stores it whole).
``validate`` checks every option before anything is written (one line, exit 2);
``resolve_checkpoints`` turns ``--denoiser``/``--dqn`` (a shipped name such as ``v1``, or
a path) into files and their sha256; ``resume_config`` rebuilds a stored run's config and
insists on the very checkpoints it started with; ``build_planner`` loads the checkpoints
and builds the planner from its own options.

The config hash leaves out what never changes a decision (``EXECUTION_ONLY``) and where
the checkpoints lie (``LOCATION_ONLY``): two clones of one experiment hash the same,
because the checkpoints enter the hash by their sha256.
"""

from __future__ import annotations

import json
import sys
from dataclasses import asdict, dataclass, fields
from pathlib import Path
from typing import Any

from .. import weights
from ..errors import OptionError, UserError, check_choice, check_float, check_int
from ..game.engine import DEFAULT_DEATH_PENALTY
from ..game.expert import DEFAULT_EXPERT_EVAL, EXPERT_EVALS
from ..planning.base import PlannerOptions
from ..planning.causal.planner import (
    CRITIC_RERANKS,
    DEFAULT_FUTURES,
    DEFAULT_GAMMA,
    DEFAULT_TAIL,
    TAILS,
    V2_RERANKS,
)
from ..planning.checkpoints import HINTS, WHAT, read_metadata
from ..planning.device import DEFAULT_DEVICE, DEVICES, resolve_device
from ..planning.maskgit.inference import PRECISIONS
from ..planning.maskgit.planner import CONSTRAINTS, RERANKS
from ..runs.registry import Registry, sha256_file

PLANNERS = ("diffusion", "expert", "dqn")
"""``--planner``: the diffusion planner (the paper's method), the teacher, the critic."""
BACKENDS = ("local", "ray")
"""``--backend``: this machine's process pool, or a Ray cluster (``pip install -e '.[ray]'``)."""
EXECUTION_ONLY = ("workers", "threads", "label", "backend", "address", "device")
"""Options that never change a decision on the CPU: kept in the config, left out of its
hash (``device``: cuda and mps may change float results, so records are comparable
within one device; docs/device.md)."""
FROM_COMMAND_LINE = ("workers", "threads", "backend", "address", "device")
"""Execution options a resume takes from its own command line, not from the stored run."""
LOCATION_ONLY = ("denoiser", "dqn")
"""Where the checkpoints are (a name or a path): kept for information, left out of the
hash, where their sha256 stands for them."""
RETIRED_KEYS = {"extra": {}}
"""Keys older versions stored, with the only value they ever had: read and dropped."""
LIMITS = {"episodes": 1_000_000, "max_steps": 10_000_000, "K": 65_536, "H": 64, "S": 64,
          "workers": 1024, "threads": 1024, "futures": 64}
"""Upper bounds of the integer options (far above any sensible run; they keep a typo from
allocating the machine away)."""
RESUME_KEEPS = ("denoiser_sha256", "dqn_sha256", "dataset_sha256")
"""Config entries no command-line option sets (never reported as ignored on resume)."""


def warn(message: str) -> None:
    print(f"Warning: {message}", file=sys.stderr)


@dataclass
class EvalConfig(PlannerOptions):
    """Every option of ``difftetris eval``: the planner's (``PlannerOptions``: K, H, S, tau,
    constraint, rerank, alpha, death_penalty, precision, compile) and these."""

    planner: str = "diffusion"
    episodes: int = 5
    seed: int = 0
    max_steps: int = 2000
    oracle_pieces: bool = False
    expert_eval: str = DEFAULT_EXPERT_EVAL
    denoiser: str | None = None
    denoiser_sha256: str | None = None
    dqn: str | None = None
    dqn_sha256: str | None = None
    dataset_sha256: str | None = None  # the denoiser's training data (from its metadata)
    label: str | None = None
    workers: int = 1
    threads: int = 1
    futures: int = DEFAULT_FUTURES
    """v2 only: imagined futures each candidate is scored under (its expectation)."""
    gamma: float = DEFAULT_GAMMA
    """v2 ``--rerank mpc`` only: the discount of the plan's rewards and the leaf value."""
    tail: str = DEFAULT_TAIL
    """v2 only: how the imagined tail enters a candidate's value (``planner_v2.TAILS``)."""
    backend: str = "local"
    address: str | None = None  # a Ray cluster (``--backend ray``); None starts one here
    device: str = DEFAULT_DEVICE
    """Where the networks run (``planning.device.DEVICES``); cpu is the reference."""

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    def hash_dict(self) -> dict[str, Any]:
        """What the config hash covers: every decision option, checkpoints by sha256."""
        d = self.to_dict()
        for k in EXECUTION_ONLY + LOCATION_ONLY:
            d.pop(k, None)
        return d

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> EvalConfig:
        """The config a stored dict describes; a key this version does not know is refused."""
        if not isinstance(d, dict):
            raise UserError("a stored eval config is not a JSON object")
        names = {f.name for f in fields(cls)}
        d = {k: v for k, v in d.items() if not (k in RETIRED_KEYS and v == RETIRED_KEYS[k])}
        unknown = sorted(set(d) - names)
        if unknown:
            raise UserError(f"the stored eval config has options this version does not know: "
                            f"{', '.join(unknown)} (written by a newer version?)")
        return cls(**d)


def validate(cfg: EvalConfig) -> None:
    """Every check that needs no file: one ``OptionError`` per bad option, before any write."""
    for name in ("episodes", "max_steps", "K", "H", "S"):
        check_int(name, getattr(cfg, name), 1, LIMITS[name])
    check_int("seed", cfg.seed, 0)
    check_int("workers", cfg.workers, 0, LIMITS["workers"])
    check_int("threads", cfg.threads, 1, LIMITS["threads"])
    check_choice("planner", cfg.planner, PLANNERS)
    check_choice("backend", cfg.backend, BACKENDS)
    check_choice("device", cfg.device, DEVICES)
    if cfg.address is not None and (cfg.backend != "ray" or not cfg.address.strip()):
        raise OptionError("address", "takes a Ray cluster address and needs --backend ray "
                          f"(got {cfg.address!r} with --backend {cfg.backend})")
    check_choice("constraint", cfg.constraint, CONSTRAINTS)
    check_choice("rerank", cfg.rerank, V2_RERANKS)
    check_int("futures", cfg.futures, 1, LIMITS["futures"])
    check_float("gamma", cfg.gamma, 0.0, 1.0)
    check_choice("tail", cfg.tail, TAILS)
    check_choice("expert_eval", cfg.expert_eval, EXPERT_EVALS)
    check_choice("precision", cfg.precision, PRECISIONS)
    check_float("tau", cfg.tau, 0.0, lo_open=True)
    check_float("alpha", cfg.alpha)
    check_float("death_penalty", cfg.death_penalty, 0.0)


def needs(cfg: EvalConfig) -> tuple[bool, bool]:
    """(needs a denoiser, needs a critic) for this config."""
    needs_denoiser = cfg.planner == "diffusion"
    needs_dqn = cfg.planner == "dqn" or (cfg.planner == "diffusion"
                                         and cfg.rerank in CRITIC_RERANKS)
    return needs_denoiser, needs_dqn


def checkpoint_path(name_or_path: str | None, kind: str) -> str:
    """The file of a shipped checkpoint name (``v1``, ``v2``, ``dqn``) or of a path."""
    return weights.resolve(name_or_path, kind)


def resolve_checkpoints(cfg: EvalConfig) -> None:
    """Fill in the checkpoints' names, sha256 and the denoiser's dataset sha256.

    Only existence and the header are checked here; ``build_planner`` loads the files.
    """
    needs_denoiser, needs_dqn = needs(cfg)
    cfg.dataset_sha256 = None
    if needs_denoiser:
        cfg.denoiser = cfg.denoiser or weights.DEFAULT_DENOISER
        path = checkpoint_path(cfg.denoiser, "denoiser")
        meta = read_metadata(path, "denoiser")
        arch = denoiser_arch(meta, path)
        if arch == "v1" and cfg.rerank not in RERANKS:
            raise OptionError("rerank", f"{cfg.rerank} needs a v2 denoiser (--denoiser v2); "
                                        f"v1 ranks by {', '.join(RERANKS)}")
        cfg.denoiser_sha256 = sha256_file(path)
        cfg.dataset_sha256 = meta.get("dataset_sha256") or None
    else:
        cfg.denoiser, cfg.denoiser_sha256 = None, None
    if needs_dqn:
        cfg.dqn = cfg.dqn or weights.DEFAULT_DQN
        path = checkpoint_path(cfg.dqn, "dqn")
        read_metadata(path, "dqn")
        cfg.dqn_sha256 = sha256_file(path)
    else:
        cfg.dqn, cfg.dqn_sha256 = None, None


def _exists(path: str, kind: str) -> None:
    p, what = Path(path), WHAT[kind]
    if p.is_dir():
        raise UserError(f"{what} checkpoint {path} is a directory, not a checkpoint file")
    if not p.is_file():
        raise UserError(f"{what} checkpoint {path} does not exist ({HINTS[kind]})")


def _resume_checkpoint(run_id: str, kind: str, recorded: str, digest: str | None,
                       given: str | None) -> str:
    """The checkpoint (name or path) to use for a resumed run (same sha256), or refuse."""
    what = WHAT[kind]
    short = (digest or "none")[:12]
    if given is not None:
        path = checkpoint_path(given, kind)
        _exists(path, kind)
        now = sha256_file(path)
        if now != digest:
            raise UserError(f"{what} checkpoint {given} (sha256 {now[:12]}) is not the one run "
                            f"{run_id} used (sha256 {short}); refusing to resume")
        return given
    shipped = weights.shipped_path(recorded, kind)
    path = checkpoint_path(recorded, kind) if recorded else ""
    if path and Path(path).is_file():
        now = sha256_file(path)
        if now == digest:
            return recorded
        which = "the shipped " if shipped else ""
        raise UserError(f"{which}{what} checkpoint {recorded} changed since run {run_id} "
                        f"started (sha256 {now[:12]}, the run used {short}); refusing to resume "
                        "(restore that file, pass a copy of it, or start a new run)")
    same = weights.shipped_with_sha256(digest, kind, sha256_file)
    if same is not None:
        warn(f"{what} checkpoint {recorded} of run {run_id} is gone; continuing with the "
             f"shipped {same} ({checkpoint_path(same, kind)}), which has the same sha256 "
             f"{short}")
        return same
    flag = "--denoiser" if kind == "denoiser" else "--dqn"
    raise UserError(f"{what} checkpoint {recorded} used by run {run_id} no longer exists; "
                    f"pass {flag} PATH to a copy with sha256 {short}")


def _ignored_options(given: EvalConfig, stored: EvalConfig) -> list[str]:
    """Decision options set on the command line (not defaults) that the resume overrides."""
    default = EvalConfig()
    out = []
    for f in fields(EvalConfig):
        if f.name in (*FROM_COMMAND_LINE, "denoiser", "dqn") or f.name in RESUME_KEEPS:
            continue
        value = getattr(given, f.name)
        if value != getattr(default, f.name) and value != getattr(stored, f.name):
            out.append(f"--{f.name.replace('_', '-')}")
    return out


def resume_config(registry: Registry, run_id: str, given: EvalConfig) -> EvalConfig:
    """The stored config of an unfinished eval run, checkpoints checked by sha256;
    the execution options (``FROM_COMMAND_LINE``: workers, threads, backend, address,
    device) come from ``given``."""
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
                                             stored.denoiser_sha256, given.denoiser)
    if needs_dqn:
        stored.dqn = _resume_checkpoint(run_id, "dqn", stored.dqn or "", stored.dqn_sha256,
                                        given.dqn)
    ignored = _ignored_options(given, stored)
    if ignored:
        warn(f"--resume continues run {run_id} with its recorded options; ignoring "
             f"{', '.join(ignored)}")
    for name in FROM_COMMAND_LINE:
        setattr(stored, name, getattr(given, name))
    validate(stored)
    return stored


def build_planner(cfg: EvalConfig):
    """The planner an eval config describes (checkpoints are loaded here, each planner
    built from its own options, the networks moved to ``cfg.device``). A device this
    machine lacks is an ``OptionError``, for every planner, before anything is loaded."""
    from ..planning.base import ExpertPlanner

    device = resolve_device(cfg.device)
    if cfg.planner == "expert":
        return ExpertPlanner(cfg.expert_eval, cfg.death_penalty)
    from ..planning.critic import DQNCritic, DQNPlanner, load_dqn

    if cfg.planner == "dqn":
        return DQNPlanner(DQNCritic(load_dqn(checkpoint_path(cfg.dqn, "dqn")).to(device)),
                          cfg.death_penalty)
    critic = None
    if cfg.rerank in CRITIC_RERANKS:
        critic = DQNCritic(load_dqn(checkpoint_path(cfg.dqn, "dqn")).to(device))
    path = checkpoint_path(cfg.denoiser, "denoiser")
    if denoiser_arch(read_metadata(path, "denoiser"), path) == "v2":
        from ..planning.causal.model import load_plan_model_v2
        from ..planning.causal.planner import PlannerV2

        return PlannerV2(load_plan_model_v2(path).to(device), oracle_pieces=cfg.oracle_pieces,
                         critic=critic, futures=cfg.futures, gamma=cfg.gamma, tail=cfg.tail,
                         **cfg.planner_options())
    from ..planning.maskgit.model import load_denoiser
    from ..planning.maskgit.planner import DiffusionPlanner

    model, _ = load_denoiser(path)
    return DiffusionPlanner(model.to(device), oracle_pieces=cfg.oracle_pieces, critic=critic,
                            **cfg.planner_options())


def denoiser_arch(meta: dict[str, str], path: str) -> str:
    """``v1`` or ``v2``: the architecture a denoiser checkpoint's format names."""
    from ..planning.causal.model import CHECKPOINT_FORMAT as V2
    from ..planning.checkpoints import check_format
    from ..planning.maskgit.model import CHECKPOINT_FORMAT as V1

    return check_format(meta, path, "denoiser", {V1: "v1", V2: "v2"})


__all__ = ["DEFAULT_DEATH_PENALTY", "EvalConfig", "build_planner", "needs", "resolve_checkpoints",
           "resume_config", "validate"]
