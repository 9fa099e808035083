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
from ..planning.architectures import (
    ALL_RERANKS,
    ARCHITECTURES,
    ArchitectureOptions,
    architecture,
    check_options,
    of_checkpoint,
    options_for,
    stored_arch,
)
from ..planning.base import CONSTRAINTS, CRITIC_RERANKS, Planner, PlannerOptions, PlanningError
from ..planning.checkpoints import HINTS, WHAT, read_metadata
from ..planning.device import DEFAULT_DEVICE, DEVICES, resolve_device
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
LOCATION_ONLY = ("denoiser", "dqn", "value", "tetris_weights")
"""Where the checkpoints are (a name or a path): kept for information, left out of the
hash, where their sha256 stands for them."""
DERIVED = ("arch",)
"""Entries that follow from others (``arch`` from the denoiser's sha256): kept in the
config, left out of the hash, so a run hashes as it did before the entry existed."""
RETIRED_KEYS = {"extra": {}}
"""Keys older versions stored, with the only value they ever had: read and dropped."""
LIMITS = {"episodes": 1_000_000, "max_steps": 10_000_000, "K": 65_536, "H": 64,
          "workers": 1024, "threads": 1024}
"""Upper bounds of the integer options (far above any sensible run; they keep a typo from
allocating the machine away)."""
RESUME_KEEPS = ("denoiser_sha256", "dqn_sha256", "dataset_sha256", "arch", "teacher_sha256",
                "value_sha256")
"""Config entries no command-line option sets (never reported as ignored on resume)."""


def warn(message: str) -> None:
    print(f"Warning: {message}", file=sys.stderr)


@dataclass
class EvalConfig(PlannerOptions, ArchitectureOptions):
    """Every option of ``difftetris eval``: the shared planner options (``PlannerOptions``:
    K, H, tau, constraint, rerank, alpha, death_penalty), each architecture's own
    (``ArchitectureOptions``: S, precision, compile for maskgit; futures, gamma, tail for
    causal; an option of another architecture than the denoiser's is refused) and these."""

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
    arch: str | None = None
    """The denoiser's architecture (``planning.architectures``), from its checkpoint."""
    tetris_weights: str | None = None
    """``--tetris-weights``: another ``tetris`` evaluation, a shipped name (``surface``:
    ``game.expert.SHIPPED_TETRIS_WEIGHTS``) or a weights file (a JSON like the shipped
    tetris_weights.json, e.g. from ``benchmarks/tune_teacher.py --out``), for every part of
    the run that plays by that evaluation; None: tetris_weights.json."""
    teacher_sha256: str | None = None
    """The sha256 of the ``tetris`` evaluation's weights file where the run plays by it
    (``--expert-eval tetris``, ``--rerank score``): the weights change play as a checkpoint
    does."""
    value: str | None = None
    """``--rerank value``: the learned value of the future (a path; ``train-value``)."""
    value_sha256: str | None = None
    label: str | None = None
    workers: int = 1
    threads: int = 1
    backend: str = "local"
    address: str | None = None  # a Ray cluster (``--backend ray``); None starts one here
    device: str = DEFAULT_DEVICE
    """Where the networks run (``planning.device.DEVICES``); cpu is the reference."""

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    def hash_dict(self) -> dict[str, Any]:
        """What the config hash covers: every decision option, checkpoints by sha256."""
        d = self.to_dict()
        for k in EXECUTION_ONLY + LOCATION_ONLY + DERIVED:
            d.pop(k, None)
        for key in ("teacher_sha256", "value_sha256"):  # runs without one hash as before
            if d.get(key) is None:
                d.pop(key, None)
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
        if "arch" not in d:  # written before the entry existed: what it was
            d = d | {"arch": stored_arch(d)}
        return cls(**d)


def validate(cfg: EvalConfig) -> None:
    """Every check that needs no file: one ``OptionError`` per bad option, before any write."""
    for name in ("episodes", "max_steps", "K", "H"):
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
    check_choice("rerank", cfg.rerank, ALL_RERANKS)
    for arch in ARCHITECTURES.values():
        options_for(arch, cfg)
    check_choice("expert_eval", cfg.expert_eval, EXPERT_EVALS)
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
        arch = of_checkpoint(meta, path)
        check_options(arch, cfg, cfg.denoiser)
        cfg.arch = arch.name
        cfg.denoiser_sha256 = sha256_file(path)
        cfg.dataset_sha256 = meta.get("dataset_sha256") or None
        needs_value = cfg.rerank in arch.value_reranks
    else:
        cfg.denoiser, cfg.denoiser_sha256, cfg.arch = None, None, None
        needs_value = False
    if needs_value:
        cfg.value = cfg.value or weights.DEFAULT_VALUE
        path = checkpoint_path(cfg.value, "value")
        read_metadata(path, "value")
        cfg.value_sha256 = sha256_file(path)
    elif cfg.value is not None:
        raise OptionError("value", f"goes with --rerank value (got --rerank {cfg.rerank})")
    else:
        cfg.value_sha256 = None
    check_tetris_weights(cfg)
    cfg.teacher_sha256 = teacher_weights_sha256(cfg)
    if needs_dqn:
        cfg.dqn = cfg.dqn or weights.DEFAULT_DQN
        path = checkpoint_path(cfg.dqn, "dqn")
        read_metadata(path, "dqn")
        cfg.dqn_sha256 = sha256_file(path)
    else:
        cfg.dqn, cfg.dqn_sha256 = None, None


def plays_tetris_evaluation(cfg: EvalConfig) -> bool:
    """Whether some part of ``cfg``'s play uses the ``tetris`` evaluation (the teacher,
    ``--rerank score`` and its tails)."""
    return ((cfg.planner == "expert" and cfg.expert_eval == "tetris")
            or (cfg.planner == "diffusion" and cfg.rerank == "score"))


def check_tetris_weights(cfg: EvalConfig) -> None:
    """``--tetris-weights``: only where the ``tetris`` evaluation plays, and a readable
    weights file (one line, exit 2, otherwise)."""
    if cfg.tetris_weights is None:
        return
    if not plays_tetris_evaluation(cfg):
        raise OptionError("tetris_weights", "goes with --planner expert --expert-eval tetris "
                          "or --rerank score (nothing else plays by the tetris evaluation)")
    from ..game.expert import checked_tetris_weights_file

    checked_tetris_weights_file(cfg.tetris_weights)


def teacher_weights_sha256(cfg: EvalConfig) -> str | None:
    """The sha256 of the ``tetris`` weights (``--tetris-weights``, else the shipped tuned
    file) where ``cfg`` plays by them, else None."""
    if not plays_tetris_evaluation(cfg):
        return None
    from ..game.expert import tetris_weights_file, tetris_weights_path

    if cfg.tetris_weights is not None:
        return weights.sha256(Path(tetris_weights_file(cfg.tetris_weights)))

    return weights.sha256(Path(str(tetris_weights_path())))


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
    flag = f"--{kind}"
    raise UserError(f"{what} checkpoint {recorded} used by run {run_id} no longer exists; "
                    f"pass {flag} PATH to a copy with sha256 {short}")


def _resume_tetris_weights(run_id: str, stored: EvalConfig, given: EvalConfig) -> None:
    """The resumed run's ``--tetris-weights``: its recorded file, or the one given, with the
    sha256 the run started with, else refuse."""
    from ..game.expert import tetris_weights_file

    path = given.tetris_weights or stored.tetris_weights
    p = Path(tetris_weights_file(path))
    now = weights.sha256(p) if p.is_file() else None
    if now != stored.teacher_sha256:
        state = "does not exist" if now is None else f"has sha256 {now[:12]}"
        raise UserError(f"tetris evaluation weights {path} {state}; run {run_id} used sha256 "
                        f"{(stored.teacher_sha256 or 'none')[:12]}; refusing to resume (pass "
                        "--tetris-weights PATH to a copy of that file)")
    stored.tetris_weights = path


def _ignored_options(given: EvalConfig, stored: EvalConfig) -> list[str]:
    """Decision options set on the command line (not defaults) that the resume overrides."""
    default = EvalConfig()
    out = []
    for f in fields(EvalConfig):
        if f.name in (*FROM_COMMAND_LINE, *LOCATION_ONLY) or f.name in RESUME_KEEPS:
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
    if stored.value_sha256 is not None:
        stored.value = _resume_checkpoint(run_id, "value", stored.value or "",
                                          stored.value_sha256, given.value)
    if stored.tetris_weights is not None:
        _resume_tetris_weights(run_id, stored, given)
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
    from ..game.expert import use_tetris_weights
    from ..planning.base import ExpertPlanner

    device = resolve_device(cfg.device)
    use_tetris_weights(cfg.tetris_weights)  # None: the shipped evaluation
    if cfg.planner == "expert":
        return ExpertPlanner(cfg.expert_eval, cfg.death_penalty)
    from ..planning.critic import DQNPlanner, load_critic

    if cfg.planner == "dqn":
        return DQNPlanner(load_critic(checkpoint_path(cfg.dqn, "dqn"), device),
                          cfg.death_penalty)
    critic = None
    if cfg.rerank in CRITIC_RERANKS:
        critic = load_critic(checkpoint_path(cfg.dqn, "dqn"), device)
    path = checkpoint_path(cfg.denoiser, "denoiser")
    arch = of_checkpoint(read_metadata(path, "denoiser"), path)
    if cfg.arch is not None and cfg.arch != arch.name:
        raise UserError(f"denoiser checkpoint {cfg.denoiser} is a {arch.name} model; the run "
                        f"was recorded with a {cfg.arch} model")
    check_options(arch, cfg, cfg.denoiser)
    model = arch.load(path).to(device)
    extra: dict[str, Any] = {}
    if cfg.rerank in arch.value_reranks:  # the learned value of the future, at the leaf
        from ..planning.value.model import load_value

        extra["value"] = load_value(checkpoint_path(cfg.value, "value"), device)
    planner = arch.build_planner(model, cfg.planner_options(), options_for(arch, cfg),
                                 critic=critic, oracle_pieces=cfg.oracle_pieces, **extra)
    if not isinstance(planner, Planner):  # a new architecture's planner must fit the loop
        raise PlanningError(f"the {arch.name} architecture built a {type(planner).__name__}, "
                            "which lacks the Planner protocol (planning.base.Planner)")
    return planner


COMMAND_ALWAYS = ("planner", "episodes", "seed", "max_steps")
"""Options ``eval_command`` always writes (the rest only where they differ from the default)."""
COMMAND_DIFFUSION = ("denoiser", "constraint", "rerank", "H", "K", "tau")
"""Options it always writes for the diffusion planner."""


def eval_command(cfg: EvalConfig) -> str:
    """The ``difftetris eval`` command line that replays ``cfg``'s decisions: every decision
    option (the denoiser by its recorded name or path, the options of its architecture
    only), without the execution options (workers, threads, backend, device)."""
    import shlex

    default = EvalConfig()
    diffusion = cfg.planner == "diffusion"
    own: set[str] = set()
    if diffusion and cfg.arch in ARCHITECTURES:
        own = {f.name for f in fields(ARCHITECTURES[cfg.arch].options)}
    skip = set(EXECUTION_ONLY) | set(DERIVED) | set(RESUME_KEEPS) | {"label"}
    if not diffusion:
        skip |= set(PlannerOptions.__dataclass_fields__) | set(ArchitectureOptions.
                                                              __dataclass_fields__)
        skip |= {"denoiser", "oracle_pieces"}
        skip.discard("death_penalty")
    else:
        skip |= set(ArchitectureOptions.__dataclass_fields__) - own
    if cfg.planner != "expert":
        skip.add("expert_eval")
    if cfg.planner != "dqn" and not (diffusion and cfg.rerank in CRITIC_RERANKS):
        skip.add("dqn")
    if cfg.value_sha256 is None and cfg.value is None:
        skip.add("value")
    keep = set(COMMAND_ALWAYS) | (set(COMMAND_DIFFUSION) | own if diffusion else set())
    if cfg.planner == "expert":
        keep.add("expert_eval")
    parts = ["difftetris", "eval"]
    for f in fields(EvalConfig):
        value = getattr(cfg, f.name)
        if f.name in skip or value is None or (f.name not in keep and
                                               value == getattr(default, f.name)):
            continue
        flag = f"--{f.name.replace('_', '-')}"
        if isinstance(value, bool):
            if value:
                parts.append(flag)
        else:
            parts += [flag, str(value)]
    if cfg.label:
        parts += ["--label", cfg.label]
    return shlex.join(parts)


__all__ = ["DEFAULT_DEATH_PENALTY", "EvalConfig", "architecture", "build_planner",
           "eval_command", "needs", "resolve_checkpoints", "resume_config", "stored_arch",
           "validate"]
