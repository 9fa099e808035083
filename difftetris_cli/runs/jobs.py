"""Pipelines that produce artifacts: ``gen-data``, ``train-denoiser``, ``train-dqn``.

Each validates its config, registers a run, works inside the one run lifecycle
(``lifecycle.run_lifecycle``: complete / failed / interrupted on Ctrl-C or SIGTERM),
writes its artifact, and records the artifact's sha256. A checkpoint's bytes hold only what
made its weights (``checkpoints.reproducible_train``); the timings go to the registry
(``metrics`` rows, the artifact's meta) and, with the machine (``machine_record``), to the
JSON sidecar.
"""

from __future__ import annotations

import json
import os
import platform
import time
from dataclasses import asdict, replace
from pathlib import Path
from typing import Any

from ..errors import OptionError, UserError
from ..game.dataset import GenDataConfig, assemble, play_teacher_episode, save_dataset
from ..planning.architectures import Architecture, architecture, of_file
from ..planning.checkpoints import tensors_sha256
from ..planning.denoiser_training import DenoiserTrainConfig, TrainHooks
from ..planning.device import resolve_device
from ..weights import resolve as checkpoint_path
from .lifecycle import run_lifecycle
from .machine import cpu_info, cpu_label
from .progress import make_progress
from .registry import Registry, check_db_path, sha256_file
from .workers import resolve_workers


def hash_config(config: dict[str, Any]) -> dict[str, Any]:
    """What a training run's config hash covers: its stored config without ``device``
    (kept in the config, out of the hash as in eval; a cpu run hashes as it did before
    the option existed)."""
    return {k: v for k, v in config.items() if k != "device"}


def machine_record() -> dict[str, Any]:
    """Where a training ran, for its sidecar (docs/reproduction.md, "Retraining"): the CPU,
    torch's thread count as the training left it, the vector ISA torch's kernels use, and
    the torch and numpy versions. The same command on another CPU may round differently."""
    import numpy
    import torch

    cpu = cpu_info()
    return {"cpu": cpu["cpu"], "cpu_label": cpu_label(cpu), "cpu_family": cpu["family"],
            "cpu_model_number": cpu["model"], "cpu_isa": cpu["isa"],
            "cpu_count": os.cpu_count(), "machine": platform.machine(),
            "torch_threads": torch.get_num_threads(),
            "torch_cpu_capability": torch.backends.cpu.get_cpu_capability(),
            "torch": torch.__version__, "numpy": numpy.__version__,
            "python": platform.python_version()}


def run_gen_data(cfg: GenDataConfig, db: str) -> dict[str, Any]:
    """Play the teacher episodes, filter, save the ``.npz``, register run and artifact."""
    with Registry(db) as registry:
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
def _init_model(cfg: DenoiserTrainConfig, arch: Architecture, horizon: int) -> Any:
    """The ``--init`` model (a shipped name or a path), checked to be of the architecture
    and shape the options ask for before anything is registered; None without ``--init``."""
    if not cfg.init:
        return None
    path = checkpoint_path(cfg.init, "denoiser")
    found = of_file(path)
    if found is not arch:
        raise UserError(f"--init {cfg.init} is a {found.name} model; --arch {cfg.arch} "
                        f"trains a {arch.name} model")
    start = arch.load(path)
    mcfg = replace(cfg.model, horizon=horizon)
    if start.cfg != mcfg:
        raise UserError(f"--init {cfg.init} has another architecture than the options ask "
                        f"for ({start.cfg} vs {mcfg})")
    return start


def run_train_denoiser(cfg: DenoiserTrainConfig, db: str) -> dict[str, Any]:
    """Train the architecture ``cfg.arch`` names (its record's ``train``) as a registered
    run, with a held-out split by episode; save and register the checkpoint (its ``train``
    metadata without the timings, run id and paths: ``checkpoints.reproducible_train``),
    write its JSON sidecar (options as typed, run id, per-epoch history with its seconds,
    the machine, the file's and the tensors' sha256)."""
    from ..game.dataset import load_dataset

    cfg.validate()
    arch = architecture(cfg.arch)
    device = resolve_device(cfg.device)  # a missing device: refused before anything loads
    arrays, meta = load_dataset(cfg.data)
    horizon = cfg.horizon or int(meta["horizon"])
    if horizon > arrays["actions"].shape[1]:
        raise OptionError("horizon", f"{horizon} exceeds the dataset's window {meta['horizon']}")
    arch.check_data(arrays, meta, cfg.data)
    start = _init_model(cfg, arch, horizon)
    with Registry(db) as registry:
        data_sha = sha256_file(cfg.data)
        config = asdict(cfg) | {"dataset_sha256": data_sha, "init_sha256": sha256_file(
            checkpoint_path(cfg.init, "denoiser")) if cfg.init else None}
        run_id = registry.start_run("train-denoiser", config, label=f"denoiser-{arch.name}",
                                    hash_config=hash_config(config))
        t0 = time.perf_counter()
        with run_lifecycle(registry, run_id), make_progress() as progress:
            task = progress.add_task(f"train-denoiser {arch.name}", total=None, info="")
            hooks = TrainHooks(
                progress=lambda done, total, info: progress.update(task, completed=done,
                                                                   total=total, info=info),
                metrics=lambda epoch, row: registry.add_metrics(run_id, epoch, row))
            trained = arch.train(cfg, arrays, meta, horizon, device, start, hooks)
            model, history = trained.model, trained.history
            train_meta = config | {"run_id": run_id, "history": history,
                                   "params": model.n_params(), "train_windows": trained.n_train,
                                   "val_windows": int(trained.n_val),
                                   "seconds": round(time.perf_counter() - t0, 1)}
            model.eval()
            arch.save(model, cfg.out, train_meta, data_sha)
            final = history[-1] if history else {}
            digest = registry.add_artifact(cfg.out, "denoiser", run_id, {
                "dataset_sha256": data_sha, "horizon": horizon, "params": model.n_params(),
                "arch": arch.name, "final": final})
            sidecar = Path(cfg.out).with_suffix(".json")
            sidecar.write_text(json.dumps(train_meta | {
                "sha256": digest, "tensors_sha256": tensors_sha256(cfg.out),
                "machine": machine_record()}, indent=2, default=str) + "\n")
        return {"run_id": run_id, "out": cfg.out, "sha256": digest, "params": model.n_params(),
                "seconds": train_meta["seconds"], "final": final}


# ============================================================================ train-dqn
def run_train_dqn(cfg, db: str) -> dict[str, Any]:
    """Train the critic (``planning.dqn_training.train_dqn``) as a registered run; write the
    checkpoint and its JSON sidecar (options as typed, run id, final metrics with the
    seconds, the machine, the file's and the tensors' sha256)."""
    from ..planning.dqn_training import train_dqn

    cfg.validate()
    resolve_device(cfg.device)  # a missing device is refused before the run is registered
    out_path = Path(cfg.out)
    sidecar = out_path.with_suffix(".json")
    if sidecar.is_dir():
        raise UserError(f"sidecar {sidecar} is a directory; choose another --out")
    check_db_path(db)
    config, demos = cfg.to_dict(), None
    if cfg.demos is not None:  # the teacher's steps, replayed beside the critic's own
        from ..game.dataset import load_dataset
        from ..game.training import demo_transitions

        arrays, _ = load_dataset(cfg.demos)
        demos = demo_transitions(arrays, cfg.reward, f"dataset {cfg.demos}")
        config |= {"demos_sha256": sha256_file(cfg.demos)}
    with Registry(db) as registry:
        run_id = registry.start_run("train-dqn", config, label="dqn",
                                    hash_config=hash_config(config))
        with run_lifecycle(registry, run_id):
            with make_progress() as progress:
                task = progress.add_task("train-dqn", total=cfg.steps, info="")

                def tick(done: int, info: str) -> None:
                    progress.update(task, completed=done, info=info)

                metrics = train_dqn(cfg, registry, run_id, tick, demos)
            if demos is not None:
                metrics["demo_transitions"] = len(demos["action"])
            meta = {"run_id": run_id, "config": cfg.model.to_dict(), "metrics": metrics}
            digest = registry.add_artifact(out_path, "dqn", run_id, meta)
            sidecar.write_text(json.dumps({"kind": "dqn", "run_id": run_id, "sha256": digest,
                                           "tensors_sha256": tensors_sha256(out_path),
                                           "checkpoint": out_path.name, "config": config,
                                           "metrics": metrics, "machine": machine_record()},
                                          indent=2, sort_keys=True) + "\n")
        return {"run_id": run_id, "out": cfg.out, "sidecar": str(sidecar), "sha256": digest,
                "transitions": metrics["transitions"], "updates": metrics["updates"],
                "episodes": metrics["episodes"], "recent_score": metrics["recent_score"],
                "recent_length": metrics["recent_length"], "seconds": metrics["seconds"]}
