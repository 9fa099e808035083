"""Shared test helpers: tiny checkpoints, bad files, the CLI in process, registry records."""

from __future__ import annotations

import hashlib
import importlib.util
import json
import sqlite3
import sys
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

import numpy as np
import torch

from difftetris_cli.cli import main
from difftetris_cli.game import engine as T
from difftetris_cli.runs.registry import DECISION_COLUMNS

ROOT = Path(__file__).resolve().parents[1]
"""The repository root (tests live in folders of their own depth)."""
TINY = {"horizon": 4, "d_model": 32, "n_layers": 1, "n_heads": 2, "d_ff": 64}
COMPARED = tuple(c for c in DECISION_COLUMNS if c not in ("run_id", "latency_ms"))
"""Every decisions column that must be identical between equal runs."""
EPISODE_COLUMNS = ("episode", "seed", "score", "lines", "steps", "termination")


@contextmanager
def benchmark_script(name: str) -> Iterator:
    """``benchmarks/NAME.py`` imported as module ``NAME`` (in ``sys.modules`` while in use,
    so its worker functions and dataclasses resolve). On exit it is removed, with the
    other benchmark scripts it imported and the ``benchmarks`` folder if it put that on
    ``sys.path``."""
    folder = ROOT / "benchmarks"
    modules, path = set(sys.modules), list(sys.path)
    spec = importlib.util.spec_from_file_location(name, folder / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    sys.modules[name] = module
    try:
        spec.loader.exec_module(module)
        yield module
    finally:
        for key in set(sys.modules) - modules:
            where = getattr(sys.modules[key], "__file__", None) or ""
            if key == name or Path(where).parent == folder:
                del sys.modules[key]
        for entry in set(sys.path) - set(path):
            if Path(entry) == folder:
                sys.path.remove(entry)


def some_boards(n: int, seed: int = 0) -> np.ndarray:
    """Boards of a game played by random feasible placements for a few dozen moves."""
    rng = np.random.default_rng(seed)
    out, rows = [], np.zeros((1, T.ROWS), np.int32)
    while len(out) < n:
        piece = int(rng.integers(T.N_PIECES))
        acts = np.flatnonzero(T.valid_mask_rows(rows, np.array([piece]))[0])
        after, _, over = T.place_rows(rows, np.array([piece]), rng.choice(acts, 1))
        rows = np.zeros((1, T.ROWS), np.int32) if over[0] or len(out) % 40 == 39 else after
        out.append(rows[0].copy())
    return np.stack(out)


class NoRegistry:
    """Stands in for ``Registry`` where a test hands a script its runs' records itself: it
    opens and closes nothing."""

    def __init__(self, *a, **k):
        pass

    def __enter__(self):
        return self

    def __exit__(self, *a):
        return False


def tiny_denoiser(path: Path, seed: int = 0, horizon: int = 4) -> Path:
    """An untrained PlanDenoiser checkpoint (~40k parameters), deterministic in ``seed``."""
    from difftetris_cli.planning.maskgit.model import DenoiserConfig, PlanDenoiser, save_denoiser

    torch.manual_seed(seed)
    model = PlanDenoiser(DenoiserConfig(**(TINY | {"horizon": horizon})))
    save_denoiser(model, path, {"tiny": True}, "0" * 64)
    return path


def foreign_safetensors(path: Path, kind: str | None = None) -> Path:
    """A valid safetensors file that is not ours (no metadata, or another ``kind``)."""
    from safetensors.torch import save_file

    save_file({"weight": torch.randn(3, 5)}, str(path),
              metadata=None if kind is None else {"kind": kind})
    return path


def truncated_copy(src: Path, dst: Path) -> Path:
    data = src.read_bytes()
    dst.write_bytes(data[: len(data) // 2])
    return dst


def run_cli(argv: list[str], capsys) -> tuple[int, str, str]:
    """``difftetris_cli.cli.main(argv)`` in process: (exit code, stdout, stderr)."""
    capsys.readouterr()
    try:
        main([str(a) for a in argv])
        code = 0
    except SystemExit as exc:
        code = exc.code if isinstance(exc.code, int) else 1
    out, err = capsys.readouterr()
    return code, out, err


def connect(db: Path) -> sqlite3.Connection:
    conn = sqlite3.connect(str(db), timeout=60)
    conn.row_factory = sqlite3.Row
    return conn


def eval_run_id(argv: list[str], capsys) -> str:
    """Run ``eval ... --format json`` in process; it must succeed; its run id."""
    code, out, err = run_cli(argv, capsys)
    assert code == 0, err
    return json.loads(out)["run_id"]


def records(db: Path, run_id: str) -> tuple[list[tuple], list[tuple]]:
    """The run's episodes rows and decisions rows (latency and run_id left out), in order."""
    conn = connect(db)
    try:
        eps = conn.execute(f"SELECT {', '.join(EPISODE_COLUMNS)} FROM episodes WHERE run_id = ? "
                           "ORDER BY episode", [run_id]).fetchall()
        decs = conn.execute(f"SELECT {', '.join(COMPARED)} FROM decisions WHERE run_id = ? "
                            "ORDER BY episode, step", [run_id]).fetchall()
    finally:
        conn.close()
    return [tuple(r) for r in eps], [tuple(r) for r in decs]


def run_ids(db: Path) -> list[str]:
    conn = connect(db)
    try:
        return [r[0] for r in conn.execute("SELECT run_id FROM runs ORDER BY rowid")]
    finally:
        conn.close()


def snapshot(folder: Path) -> dict[str, str]:
    """Every path under ``folder`` with the sha256 of its bytes ('dir' for folders)."""
    return {str(p.relative_to(folder)): (hashlib.sha256(p.read_bytes()).hexdigest()
                                         if p.is_file() else "dir")
            for p in sorted(folder.rglob("*"))}


def small_eval_args(ckpt: Path, db: Path, label: str, episodes: int, seed: int,
                    *extra: str) -> list[str]:
    """A short eval of ``ckpt`` (K=8, H=3, 30 placements): the runs the reliability and Ray
    tests replay, kill and resume."""
    return ["eval", "--denoiser", str(ckpt), "--K", "8", "--H", "3", "--episodes",
            str(episodes), "--max-steps", "30", "--seed", str(seed), "--label", label,
            "--db", str(db), *extra]


def run_row(db: Path, run_id: str) -> sqlite3.Row:
    """The ``runs`` row of ``run_id``."""
    conn = connect(db)
    try:
        return conn.execute("SELECT * FROM runs WHERE run_id = ?", [run_id]).fetchone()
    finally:
        conn.close()


def emulate_crash(db: Path, run_id: str, keep: int = 1, partial_steps: int = 4) -> None:
    """What a SIGKILL (of a process or of a driver) during episode ``keep`` leaves:
    episodes 0..keep-1, a few decisions of episode ``keep``, status ``running``."""
    conn = connect(db)
    with conn:
        conn.execute("DELETE FROM episodes WHERE run_id = ? AND episode >= ?", [run_id, keep])
        conn.execute("DELETE FROM decisions WHERE run_id = ? AND (episode > ? OR "
                     "(episode = ? AND step >= ?))", [run_id, keep, keep, partial_steps])
        conn.execute("UPDATE runs SET status = 'running', finished_at = NULL WHERE run_id = ?",
                     [run_id])
    conn.close()


def local_reference(argv: list[str], db: Path, episodes: int) -> tuple[str, list, list]:
    """Play ``difftetris ARGV`` (an eval into ``db``) once in this process: ``(run id,
    episodes rows, decisions rows)``, what every run of the same config must equal."""
    main([str(a) for a in argv])
    (run_id,) = run_ids(db)
    eps, decs = records(db, run_id)
    assert len(eps) == episodes and len(decs) == sum(e[4] for e in eps)
    return run_id, eps, decs
