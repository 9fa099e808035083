"""``difftetris bench``: how fast is one planning step, and where does its time go.

On a fixed set of realistic states (boards from seeded expert play, taken at
several stack heights) it times, in one process and interleaved state by state
(the order of the methods rotates, so load drift hits every method alike):

* ``batched_ms``: ``DiffusionPlanner.plan``, exactly the code ``eval`` runs, with
  ``start_episode(seed, i)`` before state ``i`` so every decision is reproducible;
* ``sequential_ms``: the same sampler run the paper's way, one candidate at a time
  (K x H forward passes of batch 1, the condition token recomputed in every pass,
  as the original code rebuilt everything per call), then scored one candidate at
  a time: a reference kept only for this comparison;
* ``forward_ms``: the bare denoiser floor of the batched design: the board CNN
  once and H passes on a batch of K (``none``: S passes), tokens shaped like each
  step, under ``torch.inference_mode``, nothing else;
* ``speedup = sequential_ms / batched_ms`` and ``overhead = batched_ms / forward_ms``;
* a ``breakdown`` of ``batched_ms`` into forward (the model's own calls), masks
  (``engine.valid_mask_rows``), simulation (``engine.place_rows``), scoring
  (rollout score, critic, rerank) and bookkeeping (everything else: row
  de-duplication, tensor conversion, sampling). It comes from a separate,
  instrumented run of the same decisions through the planner's own stage timers
  (``planner.timer = StageTimer()``, ``planning.timing``), and is scaled so its
  parts add up to ``batched_ms``.

The ms figures are medians over decisions (the breakdown: the instrumented run's
mean shares times ``batched_ms``). ``decisions_digest`` hashes the batched
planner's (action, chosen) on every state: with the same checkpoint and options
it must not change when the planner only gets faster (fp32 eager is the
reference). Timings on a shared machine are noisy; compare only numbers measured
in the same run, on the same machine.

``--precision bf16`` and ``--compile`` time the planner's optional fast modes
(``DenoiserRunner``): ``batched_ms`` and ``forward_ms`` are then measured in that
mode (the sequential reference stays the paper's fp32 eager way), ``compile_s`` is the
planner's construction time (graphs compiled there, never inside a timed decision),
``compiled`` says whether the compiled graphs actually ran (False after a fallback),
and ``fp32_agreement`` is the share of states whose chosen action equals the fp32
eager planner's (an untimed extra run): their ``decisions_digest`` differs from the
fp32 one by design, and this says by how much.

The causal architecture has no sequential reference and no separate forward pass: its
``breakdown`` is the planner's own parts (``PLANNER_PARTS``: model decode, the prefix's
engine calls and feasibility, the tail's plan replay, scoring, the expectimax ply and
``other``, the rest), self-timed so that they add up to the instrumented decision;
``breakdown_gap`` is their sum against the plain decisions' mean, ``decode_steps_ms`` the
decode per horizon position and ``rows_per_step`` the token rows run there.

Every record has the floor of its passes (``benchmarking.floor``): ``gflop_per_decision``
from the checkpoint's shapes and the tokens actually run, the rate this CPU sustains on
those shapes in fp32 and bf16 measured in the same run (``floor_shapes``: GFLOP/s per
token bucket), ``fp32_floor_ms``, ``bf16_floor_ms``, ``floor_ms`` (the planner's own
precision) and ``ms_per_floor = batched_ms / floor_ms``. ``batched_cpu_ms`` (causal) is the
same decisions' CPU time: on a machine whose other core is busy, wall time runs ahead of it.

``--device cuda|mps`` runs the networks there (``device`` in the record): the
``decisions_digest`` is then the GPU's, which need not equal the CPU's (docs/device.md).
"""

from __future__ import annotations

import hashlib
import json
import os
import sys
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from ..errors import OptionError, check_choice, check_float, check_int
from ..game import engine as T
from ..game import seeds
from ..game.states import realistic_states as game_states
from ..planning.architectures import (
    ALL_RERANKS,
    ARCHITECTURES,
    Architecture,
    ArchitectureOptions,
    check_options,
    of_file,
    options_for,
)
from ..planning.base import (
    CONSTRAINTS,
    CRITIC_RERANKS,
    PlannerOptions,
    PlanState,
    check_horizon,
    decoded_horizon,
)
from ..planning.critic import DQNCritic, load_critic
from ..planning.device import DEFAULT_DEVICE, DEVICES, resolve_device, synchronize
from ..planning.maskgit import planner as D
from ..planning.maskgit.inference import DenoiserRunner
from ..planning.maskgit.model import ROT_MASK, X_MASK
from ..planning.timing import NO_TIMER, StageTimer
from ..runs.machine import cpu_info, cpu_label
from ..weights import BENCH_DENOISER
from ..weights import resolve as checkpoint_path
from . import floor as F
from .sequential import SequentialReference

PAPER_GRID: tuple[tuple[int, int], ...] = tuple((k, h) for h in (8, 4) for k in (16, 32, 64))
"""The paper's K x H grid: K 16/32/64 at H 8 and 4."""
BREAKDOWN_KEYS = ("forward", "masks", "simulation", "scoring", "bookkeeping")
"""The maskgit planner's timed stages (``planning.timing``) and the rest of ``batched_ms``."""
PLANNER_PARTS = ("decode", "engine", "tail", "scoring", "expectimax", "other")
"""The causal planner's parts (``planning.timing``'s self-timed spans: the model's decode
steps, the prefix's feasibility and placements, the tail's plan replay, the rerank, the
expectimax ply) and ``other``: the rest of the decision (the beam search's arithmetic,
the futures' draw, the leaves' assembly, the Decision)."""
FLOOR_STATES = 8
"""Token batches drawn for the forward floor (reused cyclically over the states)."""


@dataclass
class BenchConfig(PlannerOptions, ArchitectureOptions):
    """Every option of ``difftetris bench``: the planner's (``PlannerOptions`` and each
    architecture's ``ArchitectureOptions``, with the paper's H=8 as the default horizon)
    and these."""

    H: int = 8
    decisions: int = 50
    sequential_decisions: int = 5
    sequential: bool = True
    threads: int = 1
    seed: int = 0
    warmup: int = 2
    denoiser: str | None = BENCH_DENOISER
    dqn: str | None = None
    value: str | None = None
    """``--rerank value``: the value model (a name or a path; default the shipped one)."""
    baseline: str | None = None
    """Another denoiser (a name or a path) timed on the same states, interleaved, for a
    speed ratio measured in one run (e.g. ``--denoiser v2 --baseline v1``)."""
    device: str = DEFAULT_DEVICE
    """Where the networks run (``planning.device.DEVICES``); the record names it."""
    tetris_weights: str | None = None
    """``--rerank score`` only: another ``tetris`` evaluation (a shipped name such as
    ``surface``, or a weights file), as ``eval --tetris-weights`` plays it; the record
    names it and its sha256 (``teacher_sha256``). None: tetris_weights.json."""

    def validate(self) -> None:
        """One ``OptionError`` per bad option (the device's availability: ``run_bench``)."""
        for name, hi in (("K", 65_536), ("H", 64), ("decisions", 100_000), ("threads", 1024)):
            check_int(name, getattr(self, name), 1, hi)
        check_int("sequential_decisions", self.sequential_decisions, 0, 100_000)
        check_int("warmup", self.warmup, 0, 100_000)
        check_int("seed", self.seed, 0)
        check_choice("constraint", self.constraint, CONSTRAINTS)
        check_choice("rerank", self.rerank, ALL_RERANKS)
        for arch in ARCHITECTURES.values():
            options_for(arch, self)
        check_float("alpha", self.alpha, 0.0)
        check_float("tau", self.tau, 0.0, lo_open=True)
        check_float("death_penalty", self.death_penalty, 0.0)
        check_choice("device", self.device, DEVICES)
        if self.tetris_weights is not None and self.rerank != "score":
            raise OptionError("tetris_weights", f"goes with --rerank score (got {self.rerank})")


def _note(msg: str) -> None:
    print(msg, file=sys.stderr, flush=True)


# ============================================================================ models and states
def load_bench_denoiser(name_or_path: str | None) -> tuple[Any, str, Architecture]:
    """The denoiser to time (a shipped name, a path, or the shipped default), the name it
    is recorded by (the shipped name, else the path as given) and its architecture (by
    the checkpoint's format)."""
    path = checkpoint_path(name_or_path, "denoiser")
    arch = of_file(path)
    return arch.load(path), checkpoint_name(name_or_path or BENCH_DENOISER), arch


def checkpoint_name(name_or_path: str) -> str:
    """How a record names a checkpoint: a shipped name stays a name; a path is made
    relative to the working directory when it lies below it (no machine paths in
    committed records)."""
    from .. import weights

    for table in (weights.DENOISERS, weights.CRITICS):
        if name_or_path in table:
            return name_or_path
        for name, shipped in table.items():
            try:
                if Path(name_or_path).resolve() == shipped:
                    return name
            except (OSError, ValueError):
                pass
    try:
        return str(Path(name_or_path).resolve().relative_to(Path.cwd()))
    except ValueError:
        return str(name_or_path)


def load_bench_critic(name_or_path: str | None) -> tuple[DQNCritic, str]:
    """The critic for the critic reranks (a path or the shipped one) and its file."""
    path = checkpoint_path(name_or_path, "dqn")
    return load_critic(path), checkpoint_name(name_or_path or "dqn")


def realistic_states(n: int, seed: int = 0) -> list[PlanState]:
    """``game.states.realistic_states`` as the planner's ``PlanState`` objects."""
    return [PlanState(rows, piece, nxt) for rows, piece, nxt in game_states(n, seed)]


# ============================================================================ forward floor
def floor_tokens(K: int, H: int, constraint: str, S: int,
                 rng: np.random.Generator) -> list[tuple[torch.Tensor, torch.Tensor, int | None]]:
    """The token batches of one decision's passes: ``(rot (K,H), x (K,H), position)``.

    ``mask``: step h has h known (random) placements, the rest [MASK]. ``none``: each
    MaskGIT step has as many known positions as the cosine schedule leaves.
    """
    out = []
    if constraint == "mask":
        plan = [(h, h) for h in range(H)]
    else:
        masked, plan = H, []
        for n_masked in D.maskgit_schedule(H, S):
            if masked == 0:
                break
            plan.append((H - masked, None))
            masked = n_masked
    for n_known, position in plan:
        known = np.zeros((K, H), dtype=bool)
        known[:, :n_known] = True
        rot = np.where(known, rng.integers(4, size=(K, H)), ROT_MASK)
        xs = np.where(known, rng.integers(10, size=(K, H)), X_MASK)
        out.append((torch.from_numpy(rot), torch.from_numpy(xs), position))
    return out


@torch.inference_mode()
def forward_floor_ms(runner: DenoiserRunner, state: PlanState,
                     tokens: list[tuple[torch.Tensor, torch.Tensor, int | None]]) -> float:
    """ms of the bare passes of one decision: the condition once, then every token batch
    through the runner's forward (encode and both heads, at ``position`` when given).

    ``runner`` is the planner's ``DenoiserRunner``, so the floor is measured in the
    planner's own mode (precision, compiled or not).
    """
    t0 = time.perf_counter()
    cond = runner.condition(state.rows, state.piece, state.next_piece)
    for rot, xs, position in tokens:
        runner.forward(cond, rot, xs, position)
    synchronize(runner.device)  # a GPU's passes are queued: wait for them
    return (time.perf_counter() - t0) * 1e3


# ============================================================================ the bench
def _median(values: Sequence[float]) -> float | None:
    return float(np.median(values)) if len(values) else None


def _round(v: float | None, nd: int = 3) -> float | None:
    return None if v is None else round(float(v), nd)


def _spread(n: int, m: int) -> set[int]:
    """``m`` state indices spread evenly over ``range(n)`` (every height bin is hit)."""
    if m <= 0:
        return set()
    return {int(i) for i in np.linspace(0, n - 1, num=min(m, n)).round()}


def run_bench(cfg: BenchConfig, model: Any = None, critic: Any = None,
              states: list[PlanState] | None = None, source: str | None = None,
              critic_source: str | None = None,
              progress: Callable[[str], None] | None = _note,
              arch: Architecture | None = None) -> dict[str, Any]:
    """Measure one configuration; the result is the ``--json`` record (see module doc).

    ``model``/``critic``/``states`` may be passed in to share them across a grid (``arch``
    with ``model``); the networks are moved to ``cfg.device`` (an ``OptionError`` if this
    machine lacks it). An option the denoiser's architecture does not use is refused.
    """
    device = resolve_device(cfg.device)
    if model is None:
        model, source, arch = load_bench_denoiser(cfg.denoiser)
    check_options(arch, cfg, cfg.denoiser)
    model.to(device)
    check_horizon(cfg.H, model.cfg.horizon, cfg.tail)
    if cfg.rerank in CRITIC_RERANKS and critic is None:
        critic, critic_source = load_bench_critic(cfg.dqn)
    if cfg.rerank not in CRITIC_RERANKS:
        critic, critic_source = None, None
    if isinstance(critic, DQNCritic):
        critic.net.to(device)
    if states is None:
        states = realistic_states(cfg.decisions, cfg.seed)
    states = states[: cfg.decisions]
    teacher = _use_tetris_weights(cfg.tetris_weights)
    old_threads = torch.get_num_threads()
    torch.set_num_threads(cfg.threads)
    try:
        result = _measure_arch(cfg, arch, model, critic, states, source, critic_source,
                               progress)
        if cfg.baseline is not None:
            base_cfg = BenchConfig(**{**asdict(cfg), "denoiser": cfg.baseline, "baseline": None,
                                      "sequential": False})
            result |= _baseline(base_cfg, result, states, critic, progress)
        return (result | {"device": str(device), "tetris_weights": cfg.tetris_weights,
                          "teacher_sha256": teacher}
                | _checkpoint_digests(cfg, critic_source))
    finally:
        torch.set_num_threads(old_threads)
        if cfg.tetris_weights is not None:
            from ..game.expert import use_tetris_weights

            use_tetris_weights(None)


def _use_tetris_weights(name_or_path: str | None) -> str | None:
    """Make ``--tetris-weights`` the process' evaluation, as ``build_planner`` does for an
    eval: each bench sets it, None the shipped tetris_weights.json (whatever an earlier
    run in the process left). Returns the file's sha256 (None for the shipped one). A
    missing or unreadable file is a one-line ``UserError``."""
    from .. import weights
    from ..game.expert import checked_tetris_weights_file, use_tetris_weights

    if name_or_path is None:
        use_tetris_weights(None)
        return None
    path = checked_tetris_weights_file(name_or_path)
    use_tetris_weights(str(path))
    return weights.sha256(path)


def _checkpoint_digests(cfg: BenchConfig, critic_source: str | None) -> dict[str, str | None]:
    """The sha256 of the checkpoints a record names (by shipped name or relative path)."""
    from .. import weights

    path = Path(checkpoint_path(cfg.denoiser or BENCH_DENOISER, "denoiser"))
    critic = Path(checkpoint_path(cfg.dqn, "dqn")) if critic_source else None
    return {"denoiser_sha256": weights.sha256(path) if path.is_file() else None,
            "critic_sha256": weights.sha256(critic) if critic and critic.is_file() else None}


def _measure_arch(cfg: BenchConfig, arch: Architecture, model: Any, critic: Any,
                  states: list[PlanState], source: str | None, critic_source: str | None,
                  progress: Callable[[str], None] | None) -> dict[str, Any]:
    """The record of one architecture's planner: with the sequential reference and the
    forward floor where the architecture has them, else the planner's own timings."""
    if "sequential_reference" in arch.capabilities:
        result = _measure(cfg, arch, model, critic, states, source, critic_source, progress)
    else:
        result = _measure_planner(cfg, arch, model, critic, states, source, critic_source,
                                  progress)
    return {"arch": arch.name, **result}


def _baseline(cfg: BenchConfig, result: dict[str, Any], states: list[PlanState], critic: Any,
              progress: Callable[[str], None] | None) -> dict[str, Any]:
    """The baseline denoiser's record on the same states; the ratio of the medians."""
    model, source, arch = load_bench_denoiser(cfg.denoiser)
    check_options(arch, cfg, cfg.denoiser)
    model.to(resolve_device(cfg.device))
    base = _measure_arch(cfg, arch, model, critic, states, source, None, progress)
    ratio = (base["batched_ms"] / result["batched_ms"]
             if base["batched_ms"] and result["batched_ms"] else None)
    return {"baseline": source, "baseline_arch": arch.name, "baseline_ms": base["batched_ms"],
            "speedup_vs_baseline": _round(ratio, 2),
            "baseline_digest": base["decisions_digest"]}


def _build(cfg: BenchConfig, arch: Architecture, model: Any, critic: Any, **options: Any):
    """The planner ``eval`` would build for these options (``options`` overrides some of
    the architecture's own, e.g. the fp32 reference of a bf16 run)."""
    opts = options_for(arch, cfg)
    for k, v in options.items():
        setattr(opts, k, v)
    extra: dict[str, Any] = {}
    if cfg.rerank in arch.value_reranks:  # the learned value of the future at the leaf
        from ..planning.value.model import load_value

        extra["value"] = load_value(checkpoint_path(cfg.value, "value"))
    return arch.build_planner(model, cfg.planner_options(), opts, critic=critic, **extra)


def _measure_planner(cfg: BenchConfig, arch: Architecture, model: Any, critic: Any,
                     states: list[PlanState], source: str | None, critic_source: str | None,
                     progress: Callable[[str], None] | None) -> dict[str, Any]:
    """``planner.plan`` timed on every state (after ``warmup`` untimed calls), with the
    breakdown from its parts (``PLANNER_PARTS``: the sampler's model decode, engine and
    tail replay, the rerank's scoring and expectimax ply, and ``other``, the rest of the
    decision) and the floor of its passes (``floor``). No one-candidate-at-a-time
    reference and no separate forward pass.

    Each state is planned twice, in turn (the order alternates): plain (``batched_ms``)
    and instrumented (``planner.timer = StageTimer()``), whose parts are the planner's
    own self-timed spans, so they add up to that decision's whole time by construction
    (``other`` is what no part covers). ``breakdown`` holds their means over the
    decisions, ``breakdown_ms`` their sum and ``breakdown_gap`` how far that sum is from
    the plain decisions' mean (``batched_mean_ms``): the timers' own cost and noise."""
    planner = _build(cfg, arch, model, critic)
    planner.prepare()
    n = len(states)
    for i in range(min(cfg.warmup, n)):
        planner.start_episode(cfg.seed, i)
        planner.plan(states[i])
    batched: list[float] = []
    cpu: list[float] = []  # the same decisions' CPU time (less than wall on a busy machine)
    chosen: dict[int, tuple[int, int]] = {}
    parts = {k: 0.0 for k in PLANNER_PARTS}
    decode_steps: dict[int, float] = {}
    rows: dict[int, float] = {}
    instrumented = 0.0

    def plain(i: int) -> None:
        planner.start_episode(cfg.seed, i)
        c0, t0 = time.process_time(), time.perf_counter()
        d = planner.plan(states[i])
        batched.append((time.perf_counter() - t0) * 1e3)
        cpu.append((time.process_time() - c0) * 1e3)
        chosen[i] = (d.action, d.chosen)

    def timed(i: int) -> None:
        nonlocal instrumented
        timer = StageTimer()
        planner.timer = timer
        planner.start_episode(cfg.seed, i)
        try:
            t0 = time.perf_counter()
            planner.plan(states[i])
            total = (time.perf_counter() - t0) * 1e3
        finally:
            planner.timer = NO_TIMER
        instrumented += total
        own = {k: timer.stages.get(k, 0.0) * 1e3 for k in PLANNER_PARTS[:-1]}
        for k, v in own.items():
            parts[k] += v
        parts["other"] += total - sum(own.values())
        for name, v in timer.details.items():
            if name.startswith("decode_"):
                h = int(name.split("_")[1])
                decode_steps[h] = decode_steps.get(h, 0.0) + v * 1e3
        for name, v in timer.counts.items():
            if name.startswith("rows_"):
                t = int(name.split("_")[1])
                rows[t] = rows.get(t, 0.0) + v

    for i in range(n):
        for fn in (plain, timed) if i % 2 == 0 else (timed, plain):
            fn(i)
    batched_ms = _median(batched)
    mean_ms = float(np.mean(batched)) if batched else None
    breakdown_ms = instrumented / n if n else None
    own = asdict(options_for(arch, cfg))
    result = {
        "K": cfg.K, "H": cfg.H, "constraint": cfg.constraint, "rerank": cfg.rerank, **own,
        "batched_ms": _round(batched_ms), "sequential_ms": None, "forward_ms": None,
        "speedup": None, "overhead": None,
        "breakdown": {k: _round(v / max(n, 1)) for k, v in parts.items()},
        "batched_cpu_ms": _round(_median(cpu)),
        "breakdown_ms": _round(breakdown_ms), "batched_mean_ms": _round(mean_ms),
        "breakdown_gap": _round(breakdown_ms / mean_ms - 1 if mean_ms else None, 4),
        "decode_steps_ms": {str(h): _round(v / n) for h, v in sorted(decode_steps.items())},
        "rows_per_step": {str(t): _round(v / n, 1) for t, v in sorted(rows.items())},
        "decisions": n, "sequential_decisions": 0,
        "decisions_digest": hashlib.sha256(
            json.dumps([chosen[i] for i in range(n)]).encode()).hexdigest()[:16],
        "batched_p90_ms": _round(float(np.percentile(batched, 90))),
        "row_hours": _round(estimate_table_hours({"row": batched_ms}, workers=2), 2),
        "threads": cfg.threads, "torch": torch.__version__, "cpu_count": os.cpu_count(),
        "cpu": cpu_name(), **cpu_fields(), "denoiser": source, "critic": critic_source,
    }
    mean_rows = {t: v / max(n, 1) for t, v in rows.items()}
    result |= causal_floor(model, mean_rows, getattr(cfg, "precision", "fp32"), batched_ms)
    if progress is not None:
        progress(f"bench {arch.name} K={cfg.K} H={cfg.H} {cfg.constraint}/{cfg.rerank}: "
                 f"{result['batched_ms']} ms per decision, floor {result['floor_ms']} ms")
    return result


def causal_floor(model: Any, rows: Mapping[int, float], precision: str,
                 batched_ms: float | None) -> dict[str, Any]:
    """The floor record of a causal decision whose passes ran ``rows[t]`` token rows at
    position t (means over the decisions): positions 0 and 1 are one pass (the condition
    and the first placement), every later position one pass of its rows."""
    shapes = F.Shapes(model)
    first = {t: v for t, v in rows.items() if t <= 1}
    passes = [(sum(first.values()), shapes.causal_flops(first))] if first else []
    passes += [(v, shapes.causal_flops({t: v}, boards=0.0)) for t, v in rows.items() if t > 1]
    return _floor_record(shapes, passes, precision, batched_ms)


def maskgit_floor(model: Any, rows_per_pass: float, passes: float, horizon: int,
                  precision: str, batched_ms: float | None) -> dict[str, Any]:
    """The floor record of a maskgit decision: ``passes`` passes of ``rows_per_pass``
    unique sequence rows of ``horizon + 1`` tokens (means), the condition once."""
    shapes = F.Shapes(model)
    tokens = rows_per_pass * (horizon + 1)
    one = shapes.maskgit_flops(rows_per_pass, horizon, boards=0.0)
    whole = [(tokens, one)] * max(int(round(passes)), 1)
    whole[0] = (tokens, one + shapes.per_board)
    return _floor_record(shapes, whole, precision, batched_ms)


def _floor_record(shapes: F.Shapes, passes: list[tuple[float, float]], precision: str,
                  batched_ms: float | None) -> dict[str, Any]:
    """``floor_ms`` (in the planner's precision), both precisions' floors and rates, and
    ``ms_per_floor``; the rates measured now, on this CPU, at the passes' shapes."""
    flops = sum(f for _, f in passes)
    rate = F.rates(shapes, [t for t, _ in passes])
    out: dict[str, Any] = {"gflop_per_decision": _round(flops / 1e9, 4)}
    for name, r in rate.items():
        ms = F.floor_ms(passes, r)
        out[f"{name}_floor_ms"] = _round(ms)
        out[f"{name}_gflops"] = _round(flops / ms / 1e6 if ms else None, 1)
    floor = out.get(f"{precision}_floor_ms")
    out["floor_ms"] = floor
    out["ms_per_floor"] = _round(batched_ms / floor if batched_ms and floor else None, 2)
    out["floor_shapes"] = {name: {str(t): _round(v / 1e9, 1) for t, v in r.items()}
                           for name, r in rate.items()}  # GFLOP/s per token bucket
    return out


def cpu_name() -> str | None:
    """The CPU's model name (``/proc/cpuinfo``), for speed figures that name their CPU."""
    return cpu_info()["cpu"]


def cpu_fields() -> dict[str, Any]:
    """What tells this CPU from another that has the same model name: ``cpu_label`` (family,
    model and vector extensions in one line), ``cpu_isa`` and the ISA torch's kernels run."""
    info = cpu_info()
    return {"cpu_label": cpu_label(info), "cpu_isa": info["isa"],
            "torch_cpu_capability": torch.backends.cpu.get_cpu_capability()}


def _measure(cfg: BenchConfig, arch: Architecture, model: Any, critic: Any,
             states: list[PlanState], source: str | None, critic_source: str | None,
             progress: Callable[[str], None] | None) -> dict[str, Any]:
    """The maskgit record: batched, sequential reference, forward floor, breakdown."""
    def make_planner(precision: str, compile: bool) -> D.DiffusionPlanner:
        return _build(cfg, arch, model, critic, precision=precision, compile=compile)

    fast_mode = cfg.precision != "fp32" or cfg.compile
    t_build = time.perf_counter()
    planner = make_planner(cfg.precision, cfg.compile)
    planner.prepare()  # compiles here (never timed below)
    build_s = time.perf_counter() - t_build
    reference = SequentialReference(model, cfg.K, cfg.H, cfg.S, cfg.tau, cfg.constraint,
                                    cfg.rerank, cfg.alpha, cfg.death_penalty, critic)
    token_rng = np.random.default_rng([cfg.seed, seeds.BENCH_TOKENS])
    tokens = [floor_tokens(cfg.K, cfg.H, cfg.constraint, cfg.S, token_rng)
              for _ in range(min(len(states), FLOOR_STATES))]
    n = len(states)
    seq_idx = _spread(n, cfg.sequential_decisions) if cfg.sequential else set()
    label = f"K={cfg.K} H={cfg.H} {cfg.constraint}/{cfg.rerank}"
    if fast_mode:
        label += f" {cfg.precision}{' compiled' if cfg.compile else ''}"

    for i in range(min(cfg.warmup, n)):  # first calls allocate; never timed
        planner.start_episode(cfg.seed, i)
        planner.plan(states[i])
        forward_floor_ms(planner.runner, states[i], tokens[i % len(tokens)])
        if seq_idx:
            reference._pass(states[i], np.zeros(cfg.H, np.int64), np.zeros(cfg.H, bool), 0)

    batched: list[float] = []
    sequential: list[float] = []
    forward: list[float] = []
    parts = {k: 0.0 for k in BREAKDOWN_KEYS}
    detail = {"sampling": 0.0, "runner_overhead": 0.0}
    unique_rows, passes, mismatches = 0, 0, 0
    actions: dict[int, int] = {}
    chosen: dict[int, tuple[int, int]] = {}

    def run_batched(i: int) -> None:
        planner.start_episode(cfg.seed, i)
        c0, r0 = planner.runner.forward_calls, planner.runner.forward_rows
        t0 = time.perf_counter()
        d = planner.plan(states[i])
        batched.append((time.perf_counter() - t0) * 1e3)
        nonlocal unique_rows, passes
        passes += planner.runner.forward_calls - c0
        unique_rows += planner.runner.forward_rows - r0
        actions.setdefault(i, d.action)
        chosen.setdefault(i, (d.action, d.chosen))

    def run_instrumented(i: int) -> None:
        nonlocal mismatches
        timer = StageTimer()
        planner.start_episode(cfg.seed, i)
        planner.timer = timer
        try:
            t0 = time.perf_counter()
            d = planner.plan(states[i])
            total = time.perf_counter() - t0
        finally:
            planner.timer = NO_TIMER
        if actions.setdefault(i, d.action) != d.action:
            mismatches += 1
        for k in BREAKDOWN_KEYS[:-1]:
            parts[k] += timer.stages.get(k, 0.0) * 1e3
        parts["bookkeeping"] += (total - sum(timer.stages.values())) * 1e3
        detail["sampling"] += timer.details.get("sampling", 0.0) * 1e3
        # the runner's own work around its passes: row keys, unique, tensor conversion
        inner = timer.details.get("runner_logits", 0.0) - timer.stages.get("forward", 0.0)
        detail["runner_overhead"] += max(inner, 0.0) * 1e3

    def run_forward(i: int) -> None:
        forward.append(forward_floor_ms(planner.runner, states[i], tokens[i % len(tokens)]))

    def run_sequential(i: int) -> None:
        reference.start_episode(cfg.seed, i)
        t0 = time.perf_counter()
        d = reference.plan(states[i])
        sequential.append((time.perf_counter() - t0) * 1e3)
        feasible = T.valid_mask_rows(states[i].rows, np.array([states[i].piece]))[0]
        if cfg.constraint == "mask" and not feasible[d.action]:  # `none` may fail to act
            raise RuntimeError("sequential reference chose an infeasible action")

    t_start = time.perf_counter()
    for i in range(n):
        methods: list[Callable[[int], None]] = [run_batched, run_instrumented, run_forward]
        if i in seq_idx:
            methods.append(run_sequential)
        shift = i % len(methods)
        for fn in methods[shift:] + methods[:shift]:
            fn(i)
        if progress is not None and (i + 1) % 10 == 0 and i + 1 < n:
            progress(f"bench {label}: {i + 1}/{n} states ({time.perf_counter() - t_start:.0f} s)")
    if mismatches:
        _note(f"warning: {mismatches} instrumented decisions differ from the plain ones")
    agreement = None
    if fast_mode:  # untimed: the fp32 eager reference's decisions on the same states
        exact = make_planner("fp32", False)
        same = 0
        for i in range(n):
            exact.start_episode(cfg.seed, i)
            same += int(exact.plan(states[i]).action == chosen[i][0])
        agreement = same / n

    batched_ms = _median(batched)
    sequential_ms = _median(sequential)
    forward_ms = _median(forward)
    total_parts = sum(parts.values())
    scale = batched_ms / total_parts if total_parts > 0 else 0.0
    breakdown = {k: _round(v * scale) for k, v in parts.items()}
    result: dict[str, Any] = {
        "K": cfg.K, "H": cfg.H, "constraint": cfg.constraint, "rerank": cfg.rerank,
        "batched_ms": _round(batched_ms), "sequential_ms": _round(sequential_ms),
        "forward_ms": _round(forward_ms),
        "speedup": _round(sequential_ms / batched_ms if sequential_ms and batched_ms else None, 2),
        "overhead": _round(batched_ms / forward_ms if forward_ms else None, 2),
        "breakdown": breakdown,
        "breakdown_detail": {
            "sampling": _round(detail["sampling"] * scale),
            "runner_overhead": _round(detail["runner_overhead"] * scale),
            "unique_rows_per_pass": _round(unique_rows / passes if passes else None, 1),
        },
        "decisions": n, "sequential_decisions": len(sequential),
        "decisions_digest": hashlib.sha256(
            json.dumps([chosen[i] for i in range(n)]).encode()).hexdigest()[:16],
        "precision": cfg.precision, "compile": cfg.compile,
        "compiled": planner.runner.compiled,
        "compile_s": _round(build_s if cfg.compile else 0.0, 1),
        "fp32_agreement": _round(agreement, 3),
        "batched_p90_ms": _round(float(np.percentile(batched, 90))),
        "row_hours": _round(estimate_table_hours({"row": batched_ms}, workers=2), 2),
        "S": cfg.S, "threads": cfg.threads, "torch": torch.__version__,
        "cpu_count": os.cpu_count(), "cpu": cpu_name(), **cpu_fields(), "denoiser": source,
        "critic": critic_source,
    }
    if passes:
        result |= maskgit_floor(model, unique_rows / passes, passes / max(n, 1), cfg.H,
                                cfg.precision, batched_ms)
    if progress is not None:
        progress(f"bench {label}: batched {result['batched_ms']} ms, forward "
                 f"{result['forward_ms']} ms, sequential {result['sequential_ms']} ms")
    return result


def run_grid(cfg: BenchConfig, grid: Sequence[tuple[int, int]] = PAPER_GRID,
             progress: Callable[[str], None] | None = _note) -> list[dict[str, Any]]:
    """``run_bench`` over a K x H grid, sharing the model, the critic and the states.

    Configurations whose H exceeds the denoiser's horizon are skipped with a note.
    """
    resolve_device(cfg.device)  # a missing device is refused before anything loads
    model, source, arch = load_bench_denoiser(cfg.denoiser)
    check_options(arch, cfg, cfg.denoiser)
    critic, critic_source = (None, None)
    if cfg.rerank in CRITIC_RERANKS:
        critic, critic_source = load_bench_critic(cfg.dqn)
    states = realistic_states(cfg.decisions, cfg.seed)
    out = []
    for K, H in grid:
        if decoded_horizon(H, cfg.tail) > model.cfg.horizon:
            _note(f"note: skipping K={K} H={H}: above the denoiser's horizon "
                  f"{model.cfg.horizon}")
            continue
        one = BenchConfig(**{**asdict(cfg), "K": K, "H": H})
        out.append(run_bench(one, model, critic, states, source, critic_source, progress,
                             arch))
    return out


# ============================================================================ estimates and output
def estimate_table_hours(ms_per_decision_by_row: Mapping[str, float] | Sequence[float],
                         episodes: int = 100, steps: int = 2000, workers: int = 2) -> float:
    """Wall hours of the table if every episode reaches the step cap (an upper bound).

    ``ms_per_decision_by_row``: ms per decision of each row (a mapping label -> ms, or a
    sequence). One decision per placement; ``workers`` processes of one thread each,
    assumed to run at the measured single-process speed.
    """
    values = (ms_per_decision_by_row.values() if isinstance(ms_per_decision_by_row, Mapping)
              else ms_per_decision_by_row)
    total_ms = sum(float(v) for v in values) * episodes * steps
    return total_ms / 1e3 / 3600 / max(1, workers)


def render_table(results: Sequence[dict[str, Any]]):
    """A Rich table of bench records (one row per configuration): the maskgit columns
    (sequential reference, forward floor, its breakdown), or, when every record is a
    causal planner's, its parts (``PLANNER_PARTS``) and their sum against the decision."""
    from rich.table import Table

    def f(v: Any, nd: int = 1) -> str:
        return "-" if v is None else f"{v:.{nd}f}"

    causal = bool(results) and all("breakdown_ms" in r for r in results if not r.get("skipped"))
    labels = sorted({r["cpu_label"] for r in results if r.get("cpu_label")})
    table = Table(title="difftetris bench (median ms per decision; parts: mean ms)",
                  caption=f"CPU: {'; '.join(labels)}" if labels else None)
    if causal:
        cols = ("config", "ms", "p90", "floor", "x floor", *PLANNER_PARTS, "sum", "sum/mean",
                "row h")
    else:
        cols = ("config", "batched", "sequential", "forward", "speedup", "overhead", "floor",
                "x floor", "fwd", "masks", "sim", "score", "book", "row h")
    for col in cols:
        table.add_column(col, justify="left" if col == "config" else "right")
    for r in results:
        name = f"K={r['K']} H={r['H']} {r['constraint']}/{r['rerank']}"
        if r.get("tail") not in (None, "survival") and causal:
            name += f" {r['tail']}"
        if r.get("skipped"):
            table.add_row(name, *["-"] * (len(cols) - 2), "skipped")
            continue
        b = r["breakdown"]
        floor = (f(r.get("floor_ms"), 2), f(r.get("ms_per_floor"), 2))
        if causal:
            gap = r.get("breakdown_gap")
            table.add_row(name, f(r["batched_ms"], 2), f(r.get("batched_p90_ms"), 2), *floor,
                          *(f(b[k], 2) for k in PLANNER_PARTS), f(r["breakdown_ms"], 2),
                          "-" if gap is None else f"{1 + gap:.3f}", f(r.get("row_hours"), 2))
            continue
        table.add_row(name, f(r["batched_ms"]), f(r["sequential_ms"]), f(r["forward_ms"]),
                      f(r["speedup"]), f(r["overhead"], 2), *floor,
                      *(f(b[k]) for k in BREAKDOWN_KEYS), f(r.get("row_hours"), 2))
    return table


def dumps(record: Any) -> str:
    return json.dumps(record, sort_keys=False)
