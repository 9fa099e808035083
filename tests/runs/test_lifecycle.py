"""One run lifecycle for every registering command: complete / failed / interrupted, and a
SIGTERM to ``gen-data``, ``train-denoiser`` or ``train-dqn`` marks its run interrupted."""

from __future__ import annotations

import os
import signal
import sqlite3
import subprocess
import sys
import time
from pathlib import Path

import pytest

from difftetris_cli.cli import main
from difftetris_cli.runs.lifecycle import run_lifecycle
from difftetris_cli.runs.registry import Registry


def status(db: Path, run_id: str) -> str:
    con = sqlite3.connect(db)
    try:
        return con.execute("SELECT status FROM runs WHERE run_id = ?", [run_id]).fetchone()[0]
    finally:
        con.close()


@pytest.mark.parametrize("ending, expected", [
    (None, "complete"), (ValueError("boom"), "failed"), (KeyboardInterrupt(), "interrupted"),
    ("sigterm", "interrupted")])
def test_run_lifecycle_statuses(tmp_path, ending, expected):
    reg = Registry(tmp_path / "r.db")
    run_id = reg.start_run("gen-data", {"x": 1})
    stopped = []
    handler = signal.getsignal(signal.SIGTERM)
    try:
        with run_lifecycle(reg, run_id, on_stop=lambda: stopped.append(1)):
            assert status(tmp_path / "r.db", run_id) == "running"
            if ending == "sigterm":
                os.kill(os.getpid(), signal.SIGTERM)
                time.sleep(1)  # the handler raises before this ends
                pytest.fail("SIGTERM did not interrupt the block")
            elif ending is not None:
                raise ending
    except (ValueError, KeyboardInterrupt) as exc:
        assert type(exc) in (ValueError, KeyboardInterrupt)
    assert status(tmp_path / "r.db", run_id) == expected
    assert stopped == ([] if expected == "complete" else [1])
    assert signal.getsignal(signal.SIGTERM) == handler  # restored
    reg.close()


def test_a_signal_that_comes_out_as_another_error_is_an_interruption(tmp_path):
    """A SIGTERM landing inside numba's loading of a compiled kernel surfaces as a
    ``SystemError`` whose cause is ``Terminated`` (seen in CI): still ``interrupted``,
    re-raised as ``KeyboardInterrupt`` (the CLI's one line), not ``failed``."""
    from difftetris_cli.runs.lifecycle import Terminated

    reg = Registry(tmp_path / "r.db")
    run_id = reg.start_run("gen-data", {})
    with pytest.raises(KeyboardInterrupt), run_lifecycle(reg, run_id):
        try:
            raise Terminated()
        except Terminated as inner:
            raise SystemError("returned a result with an exception set") from inner
    assert status(tmp_path / "r.db", run_id) == "interrupted"
    run_id = reg.start_run("gen-data", {})
    with pytest.raises(SystemError), run_lifecycle(reg, run_id):
        raise SystemError("no signal behind this one")
    assert status(tmp_path / "r.db", run_id) == "failed"
    reg.close()


def test_failed_run_records_the_error(tmp_path):
    reg = Registry(tmp_path / "r.db")
    run_id = reg.start_run("train-dqn", {})
    with pytest.raises(RuntimeError), run_lifecycle(reg, run_id):
        raise RuntimeError("out of cheese")
    assert reg.get_run(run_id)["error"] == "RuntimeError: out of cheese"
    assert reg.get_run(run_id)["finished_at"] is not None
    reg.close()


@pytest.fixture(scope="module")
def dataset(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("lifecycle")
    out = root / "teacher.npz"
    main(["gen-data", "--episodes", "2", "--max-steps", "40", "--horizon", "4", "--top-pct",
          "100", "--out", str(out), "--db", str(root / "d.db")])
    assert out.is_file()
    return out


def _terminate_when_running(argv: list[str], db: Path, settle_s: float = 1.0) -> tuple[int, str]:
    """Start ``difftetris ARGV`` in a process, SIGTERM it once its run is ``running``."""
    proc = subprocess.Popen([sys.executable, "-m", "difftetris_cli", *argv],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        deadline = time.monotonic() + 120
        while time.monotonic() < deadline:
            if proc.poll() is not None:
                pytest.fail(f"ended before the signal: {proc.communicate()[1][-500:]}")
            if db.exists():
                try:
                    con = sqlite3.connect(db)
                    rows = con.execute("SELECT status FROM runs").fetchall()
                    con.close()
                except sqlite3.OperationalError:
                    rows = []
                if rows and rows[-1][0] == "running":
                    break
            time.sleep(0.1)
        time.sleep(settle_s)  # well inside the work, not at its first line
        proc.send_signal(signal.SIGTERM)
        _, err = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
    con = sqlite3.connect(db)
    (st,) = con.execute("SELECT status FROM runs ORDER BY started_at DESC, rowid DESC").fetchone()
    con.close()
    assert "Traceback" not in err, err
    return proc.returncode, st


def test_sigterm_interrupts_gen_data(tmp_path):
    db = tmp_path / "g.db"
    code, st = _terminate_when_running(
        ["gen-data", "--episodes", "500", "--out", str(tmp_path / "t.npz"), "--db", str(db)], db)
    assert (code, st) == (130, "interrupted")
    assert not (tmp_path / "t.npz").exists()


def test_sigterm_interrupts_train_denoiser(tmp_path, dataset):
    db = tmp_path / "t.db"
    code, st = _terminate_when_running(
        ["train-denoiser", "--data", str(dataset), "--out", str(tmp_path / "d.safetensors"),
         "--epochs", "100000", "--threads", "1", "--db", str(db)], db)
    assert (code, st) == (130, "interrupted")
    assert not (tmp_path / "d.safetensors").exists()


def test_sigterm_interrupts_train_dqn(tmp_path):
    db = tmp_path / "q.db"
    code, st = _terminate_when_running(
        ["train-dqn", "--steps", "100000000", "--out", str(tmp_path / "q.safetensors"),
         "--db", str(db)], db)
    assert (code, st) == (130, "interrupted")
    assert not (tmp_path / "q.safetensors").exists()
