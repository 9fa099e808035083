"""GPU check: training steps per second of the three networks and the planner's bench at
K=64, H=8 on one device, printed as one JSON object (docs/device.md).

For when a GPU machine is available; the project never needs one. ``--device cpu``
runs the same measurements here (small settings make it a smoke test):

    .venv/bin/python benchmarks/gpu_check.py                      # --device cuda
    .venv/bin/python benchmarks/gpu_check.py --device cpu --steps 3 --decisions 2

* ``train_steps_per_s``: ``--steps`` optimizer steps (after ``--warmup`` untimed ones) of
  the v1 denoiser (MaskGIT loss, AdamW), the v2 plan model (teacher forcing, AdamW) and
  the critic (double-DQN Huber loss, Adam), each at its default architecture and its
  training batch size, on random batches built on the CPU and moved to the device every
  step, with the loss read back every step, as the training loops do.
* ``bench``: ``run_bench`` at K=64, H=8 (no sequential reference) for v1 and v2 on the
  device: the shipped checkpoint of each when present, else an untrained model of the
  default size (``"trained": false``: timings only). Off the CPU the same bench also runs
  on the CPU, untimed for comparison, and ``same_decisions_as_cpu`` says whether the
  device chose exactly the CPU's actions (it need not: docs/device.md).

A device this machine lacks: one line on stderr, exit code 2.
"""

from __future__ import annotations

import argparse
import copy
import json
import sys
import time
from dataclasses import replace

import numpy as np
import torch

from difftetris_cli import weights
from difftetris_cli.benchmarking.bench import BenchConfig, cpu_name, load_bench_denoiser, run_bench
from difftetris_cli.errors import OptionError
from difftetris_cli.game import engine as T
from difftetris_cli.planning.architectures import architecture
from difftetris_cli.planning.causal.model import PlanModelV2, PlanModelV2Config, v2_loss
from difftetris_cli.planning.critic import DQNConfig, QNetwork
from difftetris_cli.planning.denoiser_training import DenoiserTrainConfig
from difftetris_cli.planning.device import DEVICES, resolve_device, synchronize
from difftetris_cli.planning.dqn_training import DQNTrainConfig, dqn_loss
from difftetris_cli.planning.maskgit.model import DenoiserConfig, PlanDenoiser, maskgit_loss

BATCHES = 4
"""Random batches per network, reused in turn (built once, on the CPU)."""


def _note(msg: str) -> None:
    print(msg, file=sys.stderr, flush=True)


def steps_per_second(step, steps: int, warmup: int, device: torch.device) -> float:
    """Optimizer steps per second of ``step()`` (each call: one step on the next batch)."""
    for _ in range(warmup):
        step()
    synchronize(device)
    t0 = time.perf_counter()
    for _ in range(steps):
        step()
    synchronize(device)
    return steps / (time.perf_counter() - t0)


def _boards(rng: np.random.Generator, b: int) -> torch.Tensor:
    return torch.from_numpy((rng.random((b, T.ROWS, T.COLS)) < 0.3).astype(np.float32))


MODELS = {"maskgit": PlanDenoiser, "causal": PlanModelV2}
"""The model class of each architecture (an untrained one when no checkpoint is shipped)."""


def denoiser_step(arch: str, device: torch.device, rng: np.random.Generator):
    """One training step of the v1 or v2 denoiser at the defaults, as a closure."""
    b = DenoiserTrainConfig().batch_size
    if arch == "v1":
        model: torch.nn.Module = PlanDenoiser(DenoiserConfig())
    else:
        model = PlanModelV2(PlanModelV2Config())
    h = model.cfg.horizon
    model.to(device).train()
    opt = torch.optim.AdamW(model.parameters(), lr=3e-4, weight_decay=0.01)
    gen = torch.Generator().manual_seed(0)
    batches = []
    for _ in range(BATCHES):
        pieces = torch.from_numpy(rng.integers(T.N_PIECES, size=(b, h + 1)))
        actions = torch.from_numpy(rng.integers(T.N_ACTIONS, size=(b, h)))
        valid = torch.ones((b, h), dtype=torch.bool)
        if arch == "v1":
            batches.append([_boards(rng, b), pieces[:, 0], pieces[:, 1], actions, valid])
        else:
            feasible = torch.ones((b, h, T.N_ACTIONS), dtype=torch.bool)
            batches.append([_boards(rng, b), pieces[:, 0], pieces[:, 1], pieces[:, :h],
                            actions, valid, feasible])
    turn = [0]

    def step() -> None:
        batch = [t.to(device) for t in batches[turn[0] % BATCHES]]
        turn[0] += 1
        loss = (maskgit_loss(model, *batch, generator=gen)[0] if arch == "v1"
                else v2_loss(model, *batch))
        opt.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), 1.0)
        opt.step()
        float(loss.detach())  # the training loops read the loss every step

    return step


def critic_step(device: torch.device, rng: np.random.Generator):
    """One double-DQN step of the critic at the defaults, as a closure."""
    cfg = DQNTrainConfig()
    b = cfg.batch_size
    online = QNetwork(DQNConfig()).to(device)
    target = copy.deepcopy(online).eval()
    opt = torch.optim.Adam(online.parameters(), lr=cfg.lr)
    batches = []
    for _ in range(BATCHES):
        batches.append({
            "boards": _boards(rng, b)[:, None], "next_boards": _boards(rng, b)[:, None],
            "piece": torch.from_numpy(rng.integers(T.N_PIECES, size=b)),
            "next_piece": torch.from_numpy(rng.integers(T.N_PIECES, size=b)),
            "next_next_piece": torch.from_numpy(rng.integers(T.N_PIECES, size=b)),
            "action": torch.from_numpy(rng.integers(T.N_ACTIONS, size=b)),
            "reward": torch.from_numpy(rng.standard_normal(b).astype(np.float32)),
            "next_mask": torch.ones((b, T.N_ACTIONS), dtype=torch.bool),
            "terminal": torch.zeros(b, dtype=torch.bool)})
    turn = [0]

    def step() -> None:
        batch = {k: v.to(device) for k, v in batches[turn[0] % BATCHES].items()}
        turn[0] += 1
        loss, _ = dqn_loss(online, target, batch, cfg.gamma, cfg.double_dqn, cfg.huber_delta)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(online.parameters(), cfg.grad_clip)
        opt.step()
        float(loss.detach())

    return step


def record_model(record):
    """An untrained model of the architecture's default shape."""
    return MODELS[record.name](record.model_config()())


def bench(arch: str, device: str, decisions: int, threads: int) -> dict:
    """``run_bench`` at K=64, H=8 for one architecture on ``device`` (and, off the CPU,
    the CPU's decisions digest for comparison)."""
    trained = weights.DENOISERS[arch].is_file()
    record = architecture(arch)
    if trained:
        model, source, record = load_bench_denoiser(arch)
    else:
        torch.manual_seed(0)
        model, source = record_model(record).eval(), None
    cfg = BenchConfig(K=64, H=8, decisions=decisions, sequential=False, threads=threads,
                      device=device)
    r = run_bench(cfg, model=model, source=source, progress=None, arch=record)
    out = {k: r.get(k) for k in ("batched_ms", "batched_p90_ms", "forward_ms", "breakdown",
                                 "decisions", "decisions_digest", "device", "denoiser")}
    out["trained"] = trained
    if resolve_device(device).type != "cpu":
        cpu = run_bench(replace(cfg, device="cpu"), model=model, source=source, progress=None,
                        arch=record)
        out["cpu_digest"] = cpu["decisions_digest"]
        out["same_decisions_as_cpu"] = cpu["decisions_digest"] == r["decisions_digest"]
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--device", default="cuda", help=f"one of {', '.join(DEVICES)} "
                    "(default: cuda)")
    ap.add_argument("--steps", type=int, default=200, help="timed training steps per network")
    ap.add_argument("--warmup", type=int, default=10, help="untimed steps before timing")
    ap.add_argument("--decisions", type=int, default=20, help="bench states per architecture")
    ap.add_argument("--threads", type=int, default=1, help="torch CPU threads")
    args = ap.parse_args(argv)
    try:
        device = resolve_device(args.device)
    except OptionError as exc:
        print(f"Error: {exc.as_flag()}", file=sys.stderr)
        return 2
    torch.set_num_threads(args.threads)
    rng = np.random.default_rng(0)
    torch.manual_seed(0)
    result: dict = {"device": str(device), "torch": torch.__version__, "cpu": cpu_name(),
                    "gpu": (torch.cuda.get_device_name(device) if device.type == "cuda"
                            else None),
                    "tf32": {"matmul": torch.backends.cuda.matmul.allow_tf32,
                             "cudnn": torch.backends.cudnn.allow_tf32},
                    "steps": args.steps, "threads": args.threads, "train_steps_per_s": {}}
    for name, make in (("v1", lambda: denoiser_step("v1", device, rng)),
                       ("v2", lambda: denoiser_step("v2", device, rng)),
                       ("critic", lambda: critic_step(device, rng))):
        _note(f"gpu_check: training steps of {name} on {device}")
        rate = steps_per_second(make(), args.steps, args.warmup, device)
        result["train_steps_per_s"][name] = round(rate, 2)
    result["bench"] = {}
    for arch in ("v1", "v2"):
        _note(f"gpu_check: bench {arch} K=64 H=8 on {device}")
        result["bench"][arch] = bench(arch, args.device, args.decisions, args.threads)
    print(json.dumps(result))
    return 0


if __name__ == "__main__":
    sys.exit(main())
