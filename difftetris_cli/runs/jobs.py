"""Pipelines that produce artifacts: ``gen-data``, ``train-denoiser``, ``train-dqn``.

Each validates its config, registers a run, works inside the one run lifecycle
(``lifecycle.run_lifecycle``: complete / failed / interrupted on Ctrl-C or SIGTERM),
writes its artifact, and records the artifact's sha256.
"""

from __future__ import annotations

import json
import math
import os
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

from ..errors import OptionError, UserError, check_choice, check_float, check_int
from ..game.dataset import GenDataConfig, assemble, play_teacher_episode, save_dataset
from ..planning.causal.model import PlanModelV2Config
from ..planning.device import DEFAULT_DEVICE, DEVICES, resolve_device
from ..planning.maskgit.model import DenoiserConfig
from ..weights import resolve as checkpoint_path
from .lifecycle import run_lifecycle
from .progress import make_progress
from .registry import Registry, check_db_path, sha256_file
from .workers import resolve_workers


def hash_config(config: dict[str, Any]) -> dict[str, Any]:
    """What a training run's config hash covers: its stored config without ``device``
    (kept in the config, out of the hash as in eval; a cpu run hashes as it did before
    the option existed)."""
    return {k: v for k, v in config.items() if k != "device"}


def run_gen_data(cfg: GenDataConfig, db: str) -> dict[str, Any]:
    """Play the teacher episodes, filter, save the ``.npz``, register run and artifact."""
    registry = Registry(db)
    out = Path(cfg.out)
    if out.parent == Path("data"):
        out.parent.mkdir(exist_ok=True)
    if out.is_dir():
        raise UserError(f"--out {out} is a directory; give a file path")
    run_id = registry.start_run("gen-data", asdict(cfg), label=f"data-{cfg.variant}")
    cfg_dict = asdict(cfg)
    results: list[dict[str, Any]] = []
    t0 = time.perf_counter()
    with run_lifecycle(registry, run_id):
        with make_progress() as progress:
            task = progress.add_task("teacher episodes", total=cfg.episodes, info="")

            def done(res: dict[str, Any]) -> None:
                results.append(res)
                mean = sum(r["score"] for r in results) / len(results)
                progress.update(task, advance=1, info=f"mean score {mean:.0f}")

            workers = min(resolve_workers(cfg.workers), cfg.episodes)
            if workers <= 1:
                for ep in range(cfg.episodes):
                    done(play_teacher_episode(cfg_dict, ep))
            else:
                import multiprocessing as mp
                from concurrent.futures import ProcessPoolExecutor, as_completed

                with ProcessPoolExecutor(workers, mp_context=mp.get_context("spawn")) as pool:
                    futs = [pool.submit(play_teacher_episode, cfg_dict, ep)
                            for ep in range(cfg.episodes)]
                    for fut in as_completed(futs):
                        done(fut.result())
        results.sort(key=lambda r: r["episode"])
        arrays, meta = assemble(cfg, results)
        meta["seconds"] = round(time.perf_counter() - t0, 1)
        meta["run_id"] = run_id
        save_dataset(cfg.out, arrays, meta)
        digest = registry.add_artifact(cfg.out, "dataset", run_id, meta)
    return {"run_id": run_id, "out": cfg.out, "sha256": digest, "windows": meta["windows"],
            "teacher": meta["teacher"], "kept_episodes": len(meta["kept"]["episode_ids"])}


# ============================================================================ train-denoiser
ARCHS = ("v1", "v2")
"""Denoiser architectures ``train-denoiser`` trains: v1 (the paper's PlanDenoiser) and v2."""
MODEL_CONFIGS: dict[str, type] = {"v1": DenoiserConfig, "v2": PlanModelV2Config}
"""The architecture dataclass of each arch: its defaults are the CLI's."""


@dataclass
class DenoiserTrainConfig:
    """Every option of ``difftetris train-denoiser`` (the registry stores it whole); the
    architecture is ``model``, an instance of the arch's own config dataclass."""

    data: str = "data/teacher.npz"
    out: str = "data/denoiser.safetensors"
    arch: str = "v1"
    epochs: int = 10
    batch_size: int = 256
    lr: float = 3e-4
    weight_decay: float = 0.01
    grad_clip: float = 1.0
    val_frac: float = 0.05
    warmup_steps: int = 200
    """Linear learning-rate warm-up (optimizer steps), then cosine decay to 0."""
    seed: int = 0
    threads: int = 0
    device: str = DEFAULT_DEVICE
    """Where the model and its batches live (``planning.device.DEVICES``); the checkpoint
    is written from CPU tensors either way. Only cpu is bit-reproducible."""
    max_minutes: float | None = None
    init: str | None = None
    horizon: int | None = None
    """Model horizon; None: the dataset's window length."""
    model: Any = field(default_factory=DenoiserConfig)

    def validate(self) -> None:
        """One ``OptionError`` per bad option (before any file or run row is written)."""
        check_choice("arch", self.arch, ARCHS)
        for name in ("epochs", "batch_size"):
            check_int(name, getattr(self, name), 1, 2**31 - 1)
        check_int("warmup_steps", self.warmup_steps, 0, 2**31 - 1)
        check_int("seed", self.seed, 0)
        check_int("threads", self.threads, 0, 1024)
        check_choice("device", self.device, DEVICES)
        if self.horizon is not None:
            check_int("horizon", self.horizon, 1, 64)
        check_float("lr", self.lr, 0.0, lo_open=True)
        check_float("weight_decay", self.weight_decay, 0.0)
        check_float("grad_clip", self.grad_clip, 0.0, lo_open=True)
        check_float("val_frac", self.val_frac, 0.0, 1.0, hi_open=True)
        if self.max_minutes is not None:
            check_float("max_minutes", self.max_minutes, 0.0, lo_open=True)
        m = self.model
        for name, hi in (("d_model", 4096), ("n_layers", 64), ("n_heads", 64), ("d_ff", 16384)):
            check_int(name, getattr(m, name), 1, hi)
        if m.d_model % m.n_heads:
            raise OptionError("heads", f"{m.n_heads} does not divide d_model {m.d_model}")
        check_float("dropout", m.dropout, 0.0, 1.0, hi_open=True)


def _split_by_episode(episode_ids: np.ndarray, val_frac: float, seed: int):
    eps = np.unique(episode_ids)
    rng = np.random.default_rng([seed, 17])
    n_val = int(round(len(eps) * val_frac)) if val_frac > 0 else 0
    if val_frac > 0 and len(eps) > 1:
        n_val = max(1, min(n_val, len(eps) - 1))
    val_eps = set(rng.permutation(eps)[:n_val].tolist())
    is_val = np.isin(episode_ids, list(val_eps))
    return np.flatnonzero(~is_val), np.flatnonzero(is_val)


def _tensors(arrays: dict[str, np.ndarray], idx: np.ndarray, horizon: int):
    import torch

    return (
        torch.from_numpy(arrays["boards"][idx].astype(np.float32)),
        torch.from_numpy(arrays["pieces"][idx].astype(np.int64)),
        torch.from_numpy(arrays["next_pieces"][idx].astype(np.int64)),
        torch.from_numpy(arrays["actions"][idx, :horizon].astype(np.int64)),
        torch.from_numpy(arrays["valid"][idx, :horizon].astype(bool)),
    )


def evaluate_denoiser(model, batch, generator, batch_size: int = 1024) -> dict[str, float]:
    """Validation loss (fixed masking seed) and first-action accuracy, raw and feasible-masked."""
    import torch

    from ..game import engine as T
    from ..planning.maskgit.model import ROT_MASK, X_MASK, maskgit_loss

    boards, pieces, nexts, actions, valid = batch
    dev = next(model.parameters()).device  # the passes run there, the counts on the CPU
    model.eval()
    losses, hits, hits_masked, n = [], 0, 0, len(pieces)
    with torch.no_grad():
        for s in range(0, n, batch_size):
            sl = slice(s, s + batch_size)
            part = [t[sl].to(dev) for t in batch]
            loss, _ = maskgit_loss(model, *part, generator)
            losses.append(float(loss) * len(pieces[sl]))
            b = len(pieces[sl])
            h = actions.shape[1]
            rot_in = torch.full((b, h), ROT_MASK, dtype=torch.long, device=dev)
            x_in = torch.full((b, h), X_MASK, dtype=torch.long, device=dev)
            l_rot, l_x = model(part[0], part[1], part[2], rot_in, x_in)
            joint = (l_rot[:, 0, :, None] + l_x[:, 0, None, :]).reshape(b, 40).cpu()
            hits += int((joint.argmax(1) == actions[sl, 0]).sum())
            rows = T.pack_rows(boards[sl].numpy().astype(bool))
            feas = torch.from_numpy(T.valid_mask_rows(rows, pieces[sl].numpy()))
            joint = joint.masked_fill(~feas, -1e9)
            hits_masked += int((joint.argmax(1) == actions[sl, 0]).sum())
    model.train()
    return {"val_loss": sum(losses) / max(1, n), "val_first_acc": hits / max(1, n),
            "val_first_acc_masked": hits_masked / max(1, n)}


def _init_model(cfg: DenoiserTrainConfig, mcfg: Any, load: Callable[[str], Any]):
    """The ``--init`` model (a shipped name or a path), checked to have the architecture the
    options ask for before anything is registered; None without ``--init``."""
    if not cfg.init:
        return None
    start = load(checkpoint_path(cfg.init, "denoiser"))
    if start.cfg != mcfg:
        raise UserError(f"--init {cfg.init} has another architecture than the options ask "
                        f"for ({start.cfg} vs {mcfg})")
    return start


def _start_training_run(cfg: DenoiserTrainConfig, db: str, label: str
                        ) -> tuple[Registry, str, dict[str, Any], str]:
    """Register the train-denoiser run: ``(registry, run_id, config, dataset sha256)``."""
    registry = Registry(db)
    data_sha = sha256_file(cfg.data)
    config = asdict(cfg) | {"dataset_sha256": data_sha, "init_sha256": sha256_file(
        checkpoint_path(cfg.init, "denoiser")) if cfg.init else None}
    run_id = registry.start_run("train-denoiser", config, label=label,
                                hash_config=hash_config(config))
    return registry, run_id, config, data_sha


def _fit(cfg: DenoiserTrainConfig, model, train: list, registry: Registry, run_id: str,
         t0: float, title: str, loss: Callable, validate: Callable[[], dict[str, float]],
         shown: tuple[str, ...], gen, has_val: bool) -> list[dict[str, float]]:
    """The denoisers' shared loop: AdamW, linear warm-up then cosine decay, shuffled
    batches from ``gen``, gradient clipping, per-epoch metrics (``validate()`` when there
    is a held-out split) to the registry and the progress bar; ``max_minutes`` stops after
    a whole epoch. ``loss(batch)`` is the architecture's objective. Returns the history."""
    import torch

    device = next(model.parameters()).device
    opt = torch.optim.AdamW(model.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    n = len(train[0])
    steps_per_epoch = (n + cfg.batch_size - 1) // cfg.batch_size
    total = steps_per_epoch * cfg.epochs

    def lr_factor(s: int) -> float:  # linear warm-up, then cosine decay to 0
        warm = min(1.0, (s + 1) / max(1, cfg.warmup_steps))
        return warm * 0.5 * (1 + math.cos(math.pi * min(s, total) / total))

    sched = torch.optim.lr_scheduler.LambdaLR(opt, lr_factor)
    history: list[dict[str, float]] = []
    step = 0
    with make_progress() as progress:
        task = progress.add_task(title, total=total, info="")
        for epoch in range(cfg.epochs):
            model.train()
            perm = torch.randperm(n, generator=gen)
            run_loss, seen = 0.0, 0
            for s in range(steps_per_epoch):
                idx = perm[s * cfg.batch_size:(s + 1) * cfg.batch_size]
                value = loss([t[idx].to(device) for t in train])
                opt.zero_grad(set_to_none=True)
                value.backward()
                torch.nn.utils.clip_grad_norm_(model.parameters(), cfg.grad_clip)
                opt.step()
                sched.step()
                step += 1
                run_loss += float(value.detach()) * len(idx)
                seen += len(idx)
                if step % 20 == 0:
                    progress.update(task, completed=step,
                                    info=f"epoch {epoch + 1} loss {run_loss / seen:.3f}")
            row = {"epoch": epoch + 1, "train_loss": run_loss / max(1, seen),
                   "seconds": time.perf_counter() - t0}
            if has_val:
                row |= validate()
            history.append(row)
            registry.add_metrics(run_id, epoch + 1, {k: v for k, v in row.items()
                                                     if k != "epoch"})
            progress.update(task, completed=step, info=" ".join(
                f"{k} {v:.3f}" for k, v in row.items() if k in shown))
            if cfg.max_minutes and (time.perf_counter() - t0) > 60 * cfg.max_minutes:
                break
    return history


def _finish_training(cfg: DenoiserTrainConfig, registry: Registry, run_id: str,
                     config: dict[str, Any], data_sha: str, model, history: list,
                     n_train: int, n_val: int, t0: float, horizon: int, save: Callable,
                     artifact_extra: dict[str, Any]) -> dict[str, Any]:
    """Save the checkpoint, register it, write its JSON sidecar; the run's summary."""
    train_meta = config | {"run_id": run_id, "history": history,
                           "params": model.n_params(), "train_windows": n_train,
                           "val_windows": int(n_val),
                           "seconds": round(time.perf_counter() - t0, 1)}
    model.eval()
    save(model, cfg.out, train_meta, data_sha)
    final = history[-1] if history else {}
    digest = registry.add_artifact(cfg.out, "denoiser", run_id, {
        "dataset_sha256": data_sha, "horizon": horizon, "params": model.n_params(),
        **artifact_extra, "final": final})
    sidecar = Path(cfg.out).with_suffix(".json")
    sidecar.write_text(json.dumps(train_meta | {"sha256": digest}, indent=2,
                                  default=str) + "\n")
    return {"run_id": run_id, "out": cfg.out, "sha256": digest, "params": model.n_params(),
            "seconds": train_meta["seconds"], "final": final}


def run_train_denoiser(cfg: DenoiserTrainConfig, db: str) -> dict[str, Any]:
    """MaskGIT training (DESIGN §4) with a held-out split by episode; registers the artifact."""
    import torch

    from ..game.dataset import load_dataset
    from ..planning.maskgit.model import PlanDenoiser, load_denoiser, maskgit_loss, save_denoiser

    cfg.validate()
    device = resolve_device(cfg.device)  # a missing device: refused before anything loads
    arrays, meta = load_dataset(cfg.data)
    horizon = cfg.horizon or int(meta["horizon"])
    if horizon > arrays["actions"].shape[1]:
        raise OptionError("horizon", f"{horizon} exceeds the dataset's window {meta['horizon']}")
    if cfg.arch == "v2":
        return run_train_v2(cfg, db, arrays, meta, horizon, device)
    mcfg = replace(cfg.model, horizon=horizon)
    start = _init_model(cfg, mcfg, lambda path: load_denoiser(path)[0])
    registry, run_id, config, data_sha = _start_training_run(cfg, db, "denoiser")
    with run_lifecycle(registry, run_id):
        torch.manual_seed(cfg.seed)
        torch.set_num_threads(cfg.threads or (os.cpu_count() or 1))
        gen = torch.Generator().manual_seed(cfg.seed)
        model = PlanDenoiser(mcfg)  # initialised on the CPU: the same weights on every device
        if start is not None:
            model.load_state_dict(start.state_dict())
        model.to(device)
        ep_ids = arrays.get("episode", np.zeros(len(arrays["pieces"]), np.int32))
        tr_idx, va_idx = _split_by_episode(ep_ids, cfg.val_frac, cfg.seed)
        train = _tensors(arrays, tr_idx, horizon)
        val = _tensors(arrays, va_idx, horizon) if len(va_idx) else None
        t0 = time.perf_counter()
        history = _fit(
            cfg, model, train, registry, run_id, t0, "train-denoiser",
            loss=lambda batch: maskgit_loss(model, *batch, generator=gen)[0],
            validate=lambda: evaluate_denoiser(model, val, torch.Generator().manual_seed(1)),
            shown=("train_loss", "val_loss", "val_first_acc", "val_first_acc_masked"),
            gen=gen, has_val=val is not None)
        return _finish_training(cfg, registry, run_id, config, data_sha, model, history,
                                len(tr_idx), len(va_idx), t0, horizon, save_denoiser, {})


# ============================================================================ train-dqn
def run_train_dqn(cfg, db: str) -> dict[str, Any]:
    """Train the critic (``planning.dqn_training.train_dqn``) as a registered run; write the
    checkpoint and its JSON sidecar (options, run id, final metrics)."""
    from ..planning.dqn_training import train_dqn

    cfg.validate()
    resolve_device(cfg.device)  # a missing device is refused before the run is registered
    out_path = Path(cfg.out)
    sidecar = out_path.with_suffix(".json")
    if sidecar.is_dir():
        raise UserError(f"sidecar {sidecar} is a directory; choose another --out")
    check_db_path(db)
    registry = Registry(db)
    run_id = registry.start_run("train-dqn", cfg.to_dict(), label="dqn",
                                hash_config=hash_config(cfg.to_dict()))
    with run_lifecycle(registry, run_id):
        with make_progress() as progress:
            task = progress.add_task("train-dqn", total=cfg.steps, info="")

            def tick(done: int, info: str) -> None:
                progress.update(task, completed=done, info=info)

            metrics = train_dqn(cfg, registry, run_id, tick)
        meta = {"run_id": run_id, "config": cfg.model.to_dict(), "metrics": metrics}
        digest = registry.add_artifact(out_path, "dqn", run_id, meta)
        sidecar.write_text(json.dumps({"kind": "dqn", "run_id": run_id, "sha256": digest,
                                       "checkpoint": out_path.name, "config": cfg.to_dict(),
                                       "metrics": metrics}, indent=2, sort_keys=True) + "\n")
    return {"run_id": run_id, "out": cfg.out, "sidecar": str(sidecar), "sha256": digest,
            "transitions": metrics["transitions"], "updates": metrics["updates"],
            "episodes": metrics["episodes"], "recent_score": metrics["recent_score"],
            "recent_length": metrics["recent_length"], "seconds": metrics["seconds"]}


# ============================================================================ train-denoiser v2
V2_VAL_WINDOWS = 20_000
"""Held-out windows scored after each epoch (a fixed, spread subset when there are more)."""


def _v2_tensors(arrays: dict[str, np.ndarray], idx: np.ndarray, horizon: int,
                feasible: np.ndarray) -> list:
    import torch

    return [
        torch.from_numpy(arrays["boards"][idx].astype(np.float32)),
        torch.from_numpy(arrays["pieces"][idx].astype(np.int64)),
        torch.from_numpy(arrays["next_pieces"][idx].astype(np.int64)),
        torch.from_numpy(arrays["plan_pieces"][idx, :horizon].astype(np.int64)),
        torch.from_numpy(arrays["actions"][idx, :horizon].astype(np.int64)),
        torch.from_numpy(arrays["valid"][idx, :horizon].astype(bool)),
        torch.from_numpy(feasible[idx, :horizon]),
    ]


def run_train_v2(cfg: DenoiserTrainConfig, db: str, arrays: dict[str, np.ndarray],
                 meta: dict[str, Any], horizon: int, device) -> dict[str, Any]:
    """Teacher forcing of the v2 plan model (``planning.denoiser_v2``): feasibility-masked
    cross-entropy at every valid position, held-out split by episode, AdamW with warm-up
    and cosine decay; held-out first-action accuracy and top-k coverage per epoch."""
    import torch

    from ..game import engine as T
    from ..game.dataset import DatasetError
    from ..planning.causal.model import (
        PlanModelV2,
        first_action_metrics,
        load_plan_model_v2,
        save_plan_model_v2,
        v2_loss,
        window_feasibility,
    )

    if "plan_pieces" not in arrays:
        raise DatasetError(f"dataset {cfg.data} has no plan pieces (format "
                           f"{meta.get('format')}); v2 needs the piece of every window "
                           "position: make the dataset again with this version's gen-data")
    mcfg = replace(cfg.model, horizon=horizon)
    start = _init_model(cfg, mcfg, load_plan_model_v2)
    registry, run_id, config, data_sha = _start_training_run(cfg, db, "denoiser-v2")
    with run_lifecycle(registry, run_id):
        torch.manual_seed(cfg.seed)
        torch.set_num_threads(cfg.threads or (os.cpu_count() or 1))
        gen = torch.Generator().manual_seed(cfg.seed)
        t0 = time.perf_counter()
        rows = T.pack_rows(arrays["boards"].astype(bool)).astype(np.int32)
        feasible = window_feasibility(rows, arrays["plan_pieces"][:, :horizon],
                                      arrays["actions"][:, :horizon],
                                      arrays["valid"][:, :horizon])
        model = PlanModelV2(mcfg)  # initialised on the CPU, then moved
        if start is not None:
            model.load_state_dict(start.state_dict())
        model.to(device)
        ep_ids = arrays.get("episode", np.zeros(len(arrays["pieces"]), np.int32))
        tr_idx, va_idx = _split_by_episode(ep_ids, cfg.val_frac, cfg.seed)
        if len(va_idx) > V2_VAL_WINDOWS:
            va_idx = va_idx[np.linspace(0, len(va_idx) - 1, V2_VAL_WINDOWS).astype(np.int64)]
        train = _v2_tensors(arrays, tr_idx, horizon, feasible)
        val = _v2_tensors(arrays, va_idx, horizon, feasible) if len(va_idx) else None
        del feasible

        def validate() -> dict[str, float]:
            model.eval()
            with torch.no_grad():
                row = {"val_loss": float(v2_loss(model, *[t.to(device) for t in val]))}
            fm = first_action_metrics(model, val[0], val[1], val[2], val[4], val[6])
            return row | {f"val_first_{k}": v for k, v in fm.items() if k != "n"}

        history = _fit(
            cfg, model, train, registry, run_id, t0, "train-denoiser v2",
            loss=lambda batch: v2_loss(model, *batch), validate=validate,
            shown=("train_loss", "val_loss", "val_first_accuracy", "val_first_top5"),
            gen=gen, has_val=val is not None)
        return _finish_training(cfg, registry, run_id, config, data_sha, model, history,
                                len(tr_idx), len(va_idx), t0, horizon, save_plan_model_v2,
                                {"arch": "v2"})
