"""Pipelines that produce artifacts: ``gen-data`` and ``train-denoiser``.

Each registers a run, writes its artifact, and records the artifact's sha256.
"""

from __future__ import annotations

import time
from dataclasses import asdict
from typing import Any

from .dataset import GenDataConfig, assemble, play_teacher_episode, save_dataset
from .progress import make_progress
from .registry import Registry
from .runner import resolve_workers


def run_gen_data(cfg: GenDataConfig, db: str) -> dict[str, Any]:
    """Play the teacher episodes, filter, save the ``.npz``, register run and artifact."""
    registry = Registry(db)
    run_id = registry.start_run("gen-data", asdict(cfg), label=f"data-{cfg.variant}")
    cfg_dict = asdict(cfg)
    results: list[dict[str, Any]] = []
    t0 = time.perf_counter()
    try:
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
    except KeyboardInterrupt:
        registry.set_status(run_id, "interrupted")
        raise
    except BaseException as exc:
        registry.set_status(run_id, "failed", error=f"{type(exc).__name__}: {exc}")
        raise
    registry.set_status(run_id, "complete")
    return {"run_id": run_id, "out": cfg.out, "sha256": digest, "windows": meta["windows"],
            "teacher": meta["teacher"], "kept_episodes": len(meta["kept"]["episode_ids"])}
