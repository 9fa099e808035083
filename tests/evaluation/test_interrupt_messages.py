"""What the error line of an interrupted or failed command says about the registry is
true: it names a run's status only when the run exists and has that status, and says
nothing of the registry when no run was recorded (a Ctrl-C before the run began, e.g.
while ``--backend ray`` connects to its cluster). Ray is not needed: the backends are
replaced by functions that raise."""

from __future__ import annotations

import sqlite3
from pathlib import Path

import pytest
from helpers import run_cli, run_ids, tiny_denoiser

from difftetris_cli.evaluation import runner
from difftetris_cli.evaluation.backends import ray as ray_backend
from difftetris_cli.evaluation.episode import WorkerDied
from difftetris_cli.runs import jobs
from difftetris_cli.runs.registry import Registry


def eval_args(ckpt: Path, db: Path, *extra: str) -> list:
    return ["eval", "--denoiser", ckpt, "--K", "8", "--H", "3", "--episodes", "2",
            "--max-steps", "5", "--db", db, *extra]


def gen_data_args(tmp_path: Path, db: Path) -> list:
    return ["gen-data", "--episodes", "2", "--max-steps", "5", "--workers", "1",
            "--out", tmp_path / "t.npz", "--db", db]


def status(db: Path, run_id: str) -> str:
    conn = sqlite3.connect(db)
    try:
        return conn.execute("SELECT status FROM runs WHERE run_id = ?", [run_id]).fetchone()[0]
    finally:
        conn.close()


def raises(exc: BaseException):
    def fail(*args, **kwargs):
        raise exc

    return fail


@pytest.fixture
def ckpt(tmp_path) -> Path:
    return tiny_denoiser(tmp_path / "tiny.safetensors")


def test_ctrl_c_while_connecting_to_ray_claims_no_run(ckpt, tmp_path, capsys, monkeypatch):
    """Ctrl-C where ``ray.init`` would wait: before any registry file or run row."""
    monkeypatch.setattr(ray_backend, "connect", raises(KeyboardInterrupt()))
    db = tmp_path / "runs.db"
    code, out, err = run_cli(eval_args(ckpt, db, "--backend", "ray"), capsys)
    assert (code, out) == (130, "")
    assert err.strip().splitlines() == ["Error: interrupted"], err
    assert not db.exists()


def test_ctrl_c_mid_eval_names_the_run_and_its_true_status(ckpt, tmp_path, capsys,
                                                          monkeypatch):
    monkeypatch.setattr(runner, "run_episodes_local", raises(KeyboardInterrupt()))
    db = tmp_path / "runs.db"
    code, _, err = run_cli(eval_args(ckpt, db), capsys)
    (run_id,) = run_ids(db)
    assert code == 130
    assert status(db, run_id) == "interrupted"
    (line,) = [ln for ln in err.splitlines() if ln.startswith("Error")]
    assert f"run {run_id} (marked 'interrupted')" in line and f"--resume {run_id}" in line


def test_a_dead_worker_names_the_run_and_its_true_status(ckpt, tmp_path, capsys,
                                                        monkeypatch):
    monkeypatch.setattr(runner, "run_episodes_local", raises(WorkerDied("a worker died")))
    db = tmp_path / "runs.db"
    code, _, err = run_cli(eval_args(ckpt, db), capsys)
    (run_id,) = run_ids(db)
    assert code == 2
    assert status(db, run_id) == "failed"
    (line,) = [ln for ln in err.splitlines() if ln.startswith("Error")]
    assert f"run {run_id} (marked 'failed')" in line and f"--resume {run_id}" in line


def test_ctrl_c_of_gen_data_names_its_run_only_when_it_marked_one(tmp_path, capsys,
                                                                  monkeypatch):
    """The CLI's own Ctrl-C line (every command but eval): the run it marked, else none
    (and not the run an earlier command of this process marked)."""
    db = tmp_path / "runs.db"
    monkeypatch.setattr(jobs, "play_teacher_episode", raises(KeyboardInterrupt()))
    code, _, err = run_cli(gen_data_args(tmp_path, db), capsys)
    (run_id,) = run_ids(db)
    assert code == 130 and status(db, run_id) == "interrupted"
    assert err.strip().splitlines()[-1] == (
        f"Error: interrupted (run {run_id} is marked 'interrupted' in the registry {db})"), err

    monkeypatch.setattr(Registry, "start_run", raises(KeyboardInterrupt()))
    code, _, err = run_cli(gen_data_args(tmp_path, tmp_path / "other.db"), capsys)
    assert code == 130
    assert err.strip().splitlines()[-1] == "Error: interrupted", err
    assert "registry" not in err and "marked" not in err
