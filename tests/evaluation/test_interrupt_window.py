"""A Ctrl-C or SIGTERM after ``start_run`` and before the episodes play (while the run is
claimed, the progress bars open, or while its row is being written) ends the run
``interrupted``, never ``running``; one before the run exists records none."""

from __future__ import annotations

import os
import signal
import time

import pytest
from evaluation.test_interrupt_messages import eval_args, raises, status
from helpers import run_cli, run_ids

from difftetris_cli.evaluation import runner
from difftetris_cli.runs.registry import Registry


def _signal_self(signum: int):
    def send(*args, **kwargs):
        os.kill(os.getpid(), signum)
        time.sleep(2)  # a SIGTERM's handler raises before this ends
        pytest.fail(f"signal {signum} did not stop the run")

    return send


@pytest.mark.parametrize("where", ["claim_run", "_warn_oversubscribed", "make_progress",
                                   "EvalProgress"])
def test_ctrl_c_between_start_run_and_play_marks_the_run_interrupted(ckpt, tmp_path, capsys,
                                                                     monkeypatch, where):
    if where == "claim_run":
        monkeypatch.setattr(Registry, "claim_run", raises(KeyboardInterrupt()))
    else:
        monkeypatch.setattr(runner, where, raises(KeyboardInterrupt()))
    db = tmp_path / "runs.db"
    code, _, err = run_cli(eval_args(ckpt, db), capsys)
    (run_id,) = run_ids(db)
    assert code == 130
    assert status(db, run_id) == "interrupted", err
    (line,) = [ln for ln in err.splitlines() if ln.startswith("Error")]
    assert f"run {run_id} (marked 'interrupted') has 0 of 2" in line
    assert f"--resume {run_id}" in line


def test_sigterm_before_play_marks_the_run_interrupted(ckpt, tmp_path, capsys, monkeypatch):
    monkeypatch.setattr(runner, "make_progress", _signal_self(signal.SIGTERM))
    db = tmp_path / "runs.db"
    handler = signal.getsignal(signal.SIGTERM)
    code, _, err = run_cli(eval_args(ckpt, db), capsys)
    (run_id,) = run_ids(db)
    assert code == 130 and status(db, run_id) == "interrupted", err
    assert signal.getsignal(signal.SIGTERM) == handler  # restored


@pytest.mark.parametrize("signum", [signal.SIGINT, signal.SIGTERM])
def test_a_signal_while_the_run_row_is_written_is_held_then_marks_it(ckpt, tmp_path, capsys,
                                                                     monkeypatch, signum):
    """The signal arrives inside ``start_run``: the row is written whole, then the run is
    marked ``interrupted`` (not left ``running``, nor the signal lost)."""
    start_run = Registry.start_run

    def start_and_signal(self, *args, **kwargs):
        os.kill(os.getpid(), signum)
        return start_run(self, *args, **kwargs)

    monkeypatch.setattr(Registry, "start_run", start_and_signal)
    db = tmp_path / "runs.db"
    code, _, err = run_cli(eval_args(ckpt, db), capsys)
    (run_id,) = run_ids(db)
    assert code == 130 and status(db, run_id) == "interrupted", err
    assert signal.getsignal(signal.SIGINT) == signal.default_int_handler


def test_ctrl_c_inside_start_run_records_no_run(ckpt, tmp_path, capsys, monkeypatch):
    monkeypatch.setattr(Registry, "start_run", raises(KeyboardInterrupt()))
    db = tmp_path / "runs.db"
    code, _, err = run_cli(eval_args(ckpt, db), capsys)
    assert code == 130 and run_ids(db) == []
    assert err.strip().splitlines()[-1] == "Error: interrupted", err


def test_a_refused_resume_leaves_the_other_process_run_alone(ckpt, tmp_path, capsys,
                                                             monkeypatch):
    """The claim refuses a resume of a run a live process plays: the run keeps its
    status (the lifecycle begins only once the claim is ours)."""
    db = tmp_path / "runs.db"
    monkeypatch.setattr(runner, "run_episodes_local", raises(KeyboardInterrupt()))
    code, _, _ = run_cli(eval_args(ckpt, db), capsys)
    (run_id,) = run_ids(db)
    assert code == 130 and status(db, run_id) == "interrupted"
    with Registry(db) as registry:
        registry.set_status(run_id, "running")
    from difftetris_cli.errors import UserError

    def refuse(self, run_id):
        raise UserError(f"run {run_id} is being played right now by process 1")

    monkeypatch.setattr(Registry, "claim_run", refuse)
    code, _, err = run_cli(["eval", "--resume", run_id, "--db", db], capsys)
    assert code == 2 and "being played right now" in err
    assert status(db, run_id) == "running"
