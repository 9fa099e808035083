"""Placements per second of ``DiffTetris-v0`` against tetris-gymnasium's env, side by side.

Three loops, each for about ``--seconds`` of wall time after a short warm-up, all driven
by random legal actions from a seeded numpy generator (the policy's cost is included,
and so are the resets when an episode ends):

- ``DiffTetris-v0`` (``gymnasium.make``, so with gymnasium's checker and order wrappers):
  one ``step`` is one placement; the action is drawn uniformly from
  ``env.unwrapped.action_masks()``.
- ``DiffTetrisVectorEnv`` at ``N = --num-envs`` (default 64): one ``step`` places a piece
  on every sub-env except those that the autoreset is restarting; actions are drawn
  uniformly from each row of ``envs.action_masks()``.
- ``tetris_gymnasium/Tetris`` (``gymnasium.make``, default settings, gravity on): its
  actions are primitive moves (left, right, down, rotate either way, hard drop, swap,
  no-op), all of them legal. A *placement* there is one piece locked onto the board.
  Per piece the policy plays ``r`` clockwise rotations (``r`` uniform in 0..3), then
  ``|s|`` moves left or right (``s`` uniform in -5..5), then a hard drop: the same choice
  of rotation and column that one DiffTetris action makes. Gravity moves the piece down
  one row after each primitive move, so on a tall stack a piece can lock before its hard
  drop; placements are therefore counted as the pieces the env locks (its
  ``commit_active_tetromino`` calls, counted by a thin wrapper around that method), not as
  hard drops, and the primitive steps per placement are reported too.

tetris-gymnasium is not a dependency of this project; install it for the measurement::

    .venv/bin/pip install tetris-gymnasium==0.3.1

Without it that row is skipped with a message. Run::

    .venv/bin/python benchmarks/env_throughput.py [--seconds 3] [--num-envs 64] [--json]
"""

from __future__ import annotations

import argparse
import importlib.metadata
import json
import platform
import time
from collections.abc import Callable

import gymnasium as gym
import numpy as np

import difftetris_cli  # noqa: F401  (registers DiffTetris-v0)
from difftetris_cli.game.env import DiffTetrisVectorEnv
from difftetris_cli.runs.machine import cpu_label

TETRIS_GYMNASIUM_ID = "tetris_gymnasium/Tetris"
INSTALL_HINT = "pip install tetris-gymnasium==0.3.1"


def timed(run: Callable[[float], tuple[int, int]], seconds: float) -> dict:
    """Call ``run(deadline)`` -> ``(placements, steps)``; rates per second of wall time,
    and per second of this process's CPU time (the same on an idle machine; on a shared
    one the CPU-time rate is the one that does not depend on the other load)."""
    t0, c0 = time.perf_counter(), time.process_time()
    placements, steps = run(t0 + seconds)
    elapsed, cpu = time.perf_counter() - t0, time.process_time() - c0
    return {"placements": placements, "env_steps": steps, "seconds": round(elapsed, 3),
            "cpu_seconds": round(cpu, 3),
            "placements_per_s": round(placements / elapsed, 1),
            "placements_per_cpu_s": round(placements / cpu, 1),
            "us_per_placement": round(elapsed / placements * 1e6, 2)}


def difftetris_single(seed: int) -> Callable[[float], tuple[int, int]]:
    env = gym.make("DiffTetris-v0")
    rng = np.random.default_rng(seed)
    env.reset(seed=seed)

    def run(deadline: float) -> tuple[int, int]:
        placements = 0
        while time.perf_counter() < deadline:
            for _ in range(100):
                action = int(rng.choice(np.flatnonzero(env.unwrapped.action_masks())))
                _, _, terminated, truncated, _ = env.step(action)
                placements += 1
                if terminated or truncated:
                    env.reset()
        return placements, placements

    return run


def difftetris_vector(seed: int, num_envs: int) -> Callable[[float], tuple[int, int]]:
    envs = DiffTetrisVectorEnv(num_envs)
    rng = np.random.default_rng(seed)
    envs.reset(seed=seed)
    state = {"ended": np.zeros(num_envs, dtype=bool)}

    def run(deadline: float) -> tuple[int, int]:
        placements = steps = 0
        ended = state["ended"]
        while time.perf_counter() < deadline:
            for _ in range(10):
                masks = envs.action_masks()
                keys = np.where(masks, rng.random(masks.shape), -1.0)  # uniform among legal
                _, _, terminated, truncated, _ = envs.step(keys.argmax(axis=1))
                placements += int((~ended).sum())  # ended sub-envs reset instead of placing
                ended = terminated | truncated
                steps += 1
        state["ended"] = ended
        return placements, steps

    return run


def tetris_gymnasium(seed: int) -> Callable[[float], tuple[int, int]] | None:
    try:
        import tetris_gymnasium.envs  # noqa: F401  (registers tetris_gymnasium/Tetris)
    except ImportError:
        return None
    env = gym.make(TETRIS_GYMNASIUM_ID)
    base = env.unwrapped
    acts = base.actions
    locked = [0]
    commit = base.commit_active_tetromino

    def counted_commit():  # every piece that locks, by hard drop or by gravity
        locked[0] += 1
        return commit()

    base.commit_active_tetromino = counted_commit
    rng = np.random.default_rng(seed)
    env.reset(seed=seed)

    def run(deadline: float) -> tuple[int, int]:
        locked[0] = steps = 0
        while time.perf_counter() < deadline:
            for _ in range(20):
                rotations = int(rng.integers(4))
                shift = int(rng.integers(-5, 6))
                side = acts.move_left if shift < 0 else acts.move_right
                plan = [acts.rotate_clockwise] * rotations + [side] * abs(shift) + [acts.hard_drop]
                for action in plan:
                    _, _, terminated, truncated, _ = env.step(action)
                    steps += 1
                    if terminated or truncated:
                        env.reset()
                        break
        return locked[0], steps

    return run


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=3.0, help="wall time per env")
    ap.add_argument("--num-envs", type=int, default=64, help="N of the vector env")
    ap.add_argument("--seed", type=int, default=0, help="seed of the envs and the policy")
    ap.add_argument("--json", action="store_true", help="print one JSON object instead")
    args = ap.parse_args()
    if args.seconds <= 0 or args.num_envs < 1:
        ap.error("--seconds must be > 0 and --num-envs >= 1")

    runs = {"DiffTetris-v0": difftetris_single(args.seed),
            f"DiffTetrisVectorEnv N={args.num_envs}": difftetris_vector(args.seed, args.num_envs)}
    tg = tetris_gymnasium(args.seed)
    if tg is None:
        runs[TETRIS_GYMNASIUM_ID] = None
    else:
        runs[f"{TETRIS_GYMNASIUM_ID} {importlib.metadata.version('tetris-gymnasium')}"] = tg
    rows: dict[str, dict | str] = {}
    for name, run in runs.items():
        if run is None:
            rows[name] = f"skipped: tetris-gymnasium is not installed ({INSTALL_HINT})"
            continue
        timed(run, min(0.3, args.seconds))  # warm-up
        rows[name] = timed(run, args.seconds)

    result = {"cpu": cpu_label(), "python": platform.python_version(), "numpy": np.__version__,
              "gymnasium": gym.__version__, "seconds_per_env": args.seconds, "envs": rows}
    if args.json:
        print(json.dumps(result))
        return
    print(f"CPU {result['cpu']}; python {result['python']}, numpy {result['numpy']}, "
          f"gymnasium {result['gymnasium']}; random legal actions, {args.seconds:g} s each")
    print(f"{'env':<34} {'placements/s':>13} {'us/placement':>13} {'env steps/placement':>20} "
          f"{'placements/CPU-s':>17}")
    for name, row in rows.items():
        if isinstance(row, str):
            print(f"{name:<34} {row}")
            continue
        per = row["env_steps"] / row["placements"]
        print(f"{name:<34} {row['placements_per_s']:>13,.0f} {row['us_per_placement']:>13.2f} "
              f"{per:>20.3f} {row['placements_per_cpu_s']:>17,.0f}")


if __name__ == "__main__":
    main()
