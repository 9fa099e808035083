"""Evaluation you can trust: resume after a crash, parallel workers, concurrent
writers, deterministic records, and one-line errors that write nothing.

Every run here uses a tiny untrained denoiser (horizon 4) written to a temporary folder,
K = 8, H = 3 and at most 30 placements per episode, so the file takes seconds.
"""

from __future__ import annotations

import os
import shutil
import signal
import sqlite3
import subprocess
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import pytest
import typer.main
from helpers import (
    connect,
    emulate_crash,
    foreign_safetensors,
    local_reference,
    records,
    run_cli,
    run_ids,
    run_row,
    small_eval_args,
    snapshot,
    tiny_denoiser,
    truncated_copy,
)

from difftetris_cli import weights
from difftetris_cli.cli import app
from difftetris_cli.runs import registry as registry_mod
from difftetris_cli.runs.workers import available_cores, resolve_workers

EPISODES = 3


def eval_args(ckpt: Path, db: Path, *extra: str) -> list[str]:
    return small_eval_args(ckpt, db, "reliability", EPISODES, 7, *extra)


# A subprocess eval with test-only knobs: DT_FLUSH_S (write an unfinished episode's
# decisions this often), DT_DELAY_S (sleep before each decision: only latency changes),
# DT_READY / DT_GO (announce that imports are done, then wait for the go file).
LAUNCHER = """
import os, time
import torch  # noqa: F401  (imported before the start signal)
from difftetris_cli.planning.maskgit import planner as maskgit_planner
from difftetris_cli.evaluation.backends import local
from difftetris_cli.cli import main
local.DECISION_FLUSH_S = float(os.environ.get("DT_FLUSH_S", "1.0"))
delay = float(os.environ.get("DT_DELAY_S", "0"))
if delay:
    plan = maskgit_planner.DiffusionPlanner.plan
    def slow_plan(self, state):
        time.sleep(delay)
        return plan(self, state)
    maskgit_planner.DiffusionPlanner.plan = slow_plan
if os.environ.get("DT_READY"):
    open(os.environ["DT_READY"], "w").close()
    while not os.path.exists(os.environ["DT_GO"]):
        time.sleep(0.01)
main()
"""


def launch(argv: list[str], **env: str) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-c", LAUNCHER, *argv],
                            env=os.environ | env, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)


@pytest.fixture(scope="module")
def reference(ckpt, tmp_path_factory):
    """One uninterrupted run, in this process, with --workers 1: what every run must equal."""
    db = tmp_path_factory.mktemp("reference") / "runs.db"
    _, eps, decs = local_reference(eval_args(ckpt, db), db, EPISODES)
    return eps, decs


def progress_of(db: Path) -> tuple[str, int, int] | None:
    """(run_id, finished episodes, decisions of unfinished episodes), read-only, or None."""
    if not db.exists():
        return None
    try:
        conn = sqlite3.connect(f"file:{db}?mode=ro", uri=True, timeout=5)
        try:
            row = conn.execute("SELECT run_id FROM runs").fetchone()
            if row is None:
                return None
            done = conn.execute("SELECT COUNT(*) FROM episodes").fetchone()[0]
            partial = conn.execute(
                "SELECT COUNT(*) FROM decisions WHERE episode NOT IN "
                "(SELECT episode FROM episodes)").fetchone()[0]
            return row[0], done, partial
        finally:
            conn.close()
    except sqlite3.Error:  # the file is being created
        return None


# ============================================================================ faults
@pytest.mark.parametrize("sig", [signal.SIGKILL, signal.SIGTERM], ids=["SIGKILL", "SIGTERM"])
def test_killed_mid_episode_then_resumed_equals_uninterrupted(ckpt, reference, tmp_path,
                                                              capsys, sig):
    db = tmp_path / "runs.db"
    proc = launch(eval_args(ckpt, db), DT_FLUSH_S="0", DT_DELAY_S="0.02")
    try:
        deadline = time.monotonic() + 120
        while True:
            assert proc.poll() is None, f"eval ended before the kill: {proc.communicate()}"
            assert time.monotonic() < deadline, "no partial episode seen in 120 s"
            state = progress_of(db)
            if state is not None and state[1] >= 1 and state[2] > 0:
                break
            time.sleep(0.005)
        proc.send_signal(sig)
        _, err = proc.communicate(timeout=60)
    finally:
        proc.kill()
        proc.wait()
    run_id, done, _ = progress_of(db)
    assert 1 <= done < EPISODES
    if sig == signal.SIGKILL:
        assert proc.returncode == -signal.SIGKILL
        assert run_row(db, run_id)["status"] == "running"
        assert progress_of(db)[2] > 0  # the unfinished episode's decisions are still there
    else:  # SIGTERM: status interrupted, partial rows removed, the resume command shown
        assert proc.returncode == 130, err
        assert run_row(db, run_id)["status"] == "interrupted"
        assert progress_of(db)[2] == 0
        assert f"--resume {run_id}" in err and "Traceback" not in err

    code, out, err = run_cli(["eval", "--resume", run_id, "--db", db], capsys)
    assert code == 0, err
    row = run_row(db, run_id)
    assert row["status"] == "complete" and row["finished_at"] and row["error"] is None
    assert records(db, run_id) == reference  # decision for decision, latency aside
    assert run_ids(db) == [run_id]


def test_resume_discards_partial_episode_and_replays_it(ckpt, reference, tmp_path, capsys):
    db = tmp_path / "runs.db"
    assert run_cli(eval_args(ckpt, db), capsys)[0] == 0
    (run_id,) = run_ids(db)
    emulate_crash(db, run_id, keep=1)
    code, _, err = run_cli(["eval", "--resume", run_id, "--db", db, "--workers", "1"], capsys)
    assert code == 0, err
    assert records(db, run_id) == reference


def test_resume_warns_when_it_falls_back_to_the_shipped_checkpoint(tmp_path, capsys,
                                                                   monkeypatch):
    """The recorded file is gone, the shipped one has its sha256: continue, one warning."""
    (tmp_path / "old").mkdir()
    old = tiny_denoiser(tmp_path / "old" / "denoiser.safetensors")
    shipped = tmp_path / "site-packages" / "denoiser.safetensors"
    shipped.parent.mkdir()
    shutil.copy(old, shipped)
    db, ref_db = tmp_path / "runs.db", tmp_path / "ref.db"
    assert run_cli(eval_args(old, ref_db), capsys)[0] == 0
    assert run_cli(eval_args(old, db), capsys)[0] == 0
    (run_id,) = run_ids(db)
    emulate_crash(db, run_id, keep=2)
    old.unlink()
    monkeypatch.setitem(weights.DENOISERS, weights.DEFAULT_DENOISER, shipped)
    code, _, err = run_cli(["eval", "--resume", run_id, "--db", db, "--K", "16"], capsys)
    assert code == 0, err
    warnings = [ln for ln in err.splitlines() if ln.startswith("Warning:")]
    assert len(warnings) == 2, err
    assert any("shipped" in w and str(shipped) in w for w in warnings)
    assert any("ignoring --K" in w for w in warnings)  # options come from the registry
    assert records(db, run_id) == records(ref_db, run_ids(ref_db)[0])


# ============================================================================ determinism
def test_workers_give_identical_records(ckpt, reference, tmp_path, capsys):
    db = tmp_path / "runs.db"
    code, _, err = run_cli(eval_args(ckpt, db, "--workers", "2"), capsys)
    assert code == 0, err
    (run_id,) = run_ids(db)
    assert run_row(db, run_id)["status"] == "complete"
    assert records(db, run_id) == reference


def test_same_config_same_records_and_hash(ckpt, reference, tmp_path, capsys):
    """Across runs (and, with the tests above, across processes and --workers values)."""
    db = tmp_path / "runs.db"
    for _ in range(2):
        assert run_cli(eval_args(ckpt, db), capsys)[0] == 0
    ids = run_ids(db)
    assert all(records(db, r) == reference for r in ids)
    assert len({run_row(db, r)["config_hash"] for r in ids}) == 1
    import json

    cfg = json.loads(run_row(db, ids[0])["config"])
    assert cfg["denoiser_sha256"] == registry_mod.sha256_file(ckpt)
    assert cfg["dataset_sha256"] == "0" * 64  # the denoiser's training data, from its file


def test_workers_zero_means_all_cores():
    assert resolve_workers(0) == available_cores() >= 1
    assert resolve_workers(3) == 3


# ============================================================================ concurrency
def test_two_writers_one_registry(ckpt, reference, tmp_path):
    """Two evals write to one new runs.db at once (every decision its own transaction)."""
    db = tmp_path / "runs.db"
    go = tmp_path / "go"
    procs = [launch(eval_args(ckpt, db), DT_FLUSH_S="0", DT_DELAY_S="0.01",
                    DT_READY=str(tmp_path / f"ready{i}"), DT_GO=str(go)) for i in range(2)]
    try:
        deadline = time.monotonic() + 120
        while not all((tmp_path / f"ready{i}").exists() for i in range(2)):
            assert all(p.poll() is None for p in procs), [p.communicate() for p in procs]
            assert time.monotonic() < deadline
            time.sleep(0.02)
        go.touch()
        outs = [p.communicate(timeout=180) for p in procs]
    finally:
        for p in procs:
            p.kill()
            p.wait()
    for p, (_, err) in zip(procs, outs, strict=True):
        assert p.returncode == 0, err
        assert "locked" not in err and "Traceback" not in err
    ids = run_ids(db)
    assert len(ids) == 2
    for run_id in ids:
        assert run_row(db, run_id)["status"] == "complete"
        assert records(db, run_id) == reference  # no lost rows, nothing doubled
    conn = connect(db)
    owners = [r[0] for r in conn.execute("SELECT run_id FROM decisions ORDER BY rowid")]
    conn.close()
    switches = sum(a != b for a, b in zip(owners, owners[1:], strict=False))
    assert switches >= 2, "the two writers did not overlap"


# ============================================================================ bad input
@dataclass
class Ctx:
    root: Path
    ckpt: Path
    db: Path
    template: Path
    capsys: pytest.CaptureFixture
    monkeypatch: pytest.MonkeyPatch

    def registry(self) -> Path:
        """A registry holding one complete (expert) eval run."""
        shutil.copy(self.template, self.db)
        return self.db

    def interrupted(self, ckpt: Path | None = None) -> str:
        """A diffusion run of ``ckpt`` (default: the shipped path) left as a crash leaves it."""
        argv = ["eval", "--K", "8", "--H", "2", "--episodes", "2", "--max-steps", "15",
                "--db", self.db]
        if ckpt is not None:
            argv += ["--denoiser", ckpt]
        code, _, err = run_cli(argv, self.capsys)
        assert code == 0, err
        run_id = run_ids(self.db)[-1]
        emulate_crash(self.db, run_id, keep=1)
        return run_id


def _good(c: Ctx, *extra) -> list:
    return ["eval", "--denoiser", c.ckpt, "--K", "8", "--H", "3", "--episodes", "1",
            "--max-steps", "5", "--db", c.db, *extra]


def _text(c: Ctx, name: str) -> Path:
    p = c.root / name
    p.write_text("not a checkpoint, just notes\n")
    return p


def _foreign_sqlite(c: Ctx) -> Path:
    conn = sqlite3.connect(str(c.db))
    conn.execute("CREATE TABLE users (id INTEGER PRIMARY KEY, name TEXT)")
    conn.execute("INSERT INTO users (name) VALUES ('ada')")
    conn.commit()
    conn.close()
    return c.db


def _changed(c: Ctx) -> list:
    run_id = c.interrupted(c.ckpt)
    tiny_denoiser(c.ckpt, seed=1)
    return ["eval", "--resume", run_id, "--db", c.db]


def _deleted(c: Ctx) -> list:
    run_id = c.interrupted(c.ckpt)
    c.ckpt.unlink()
    return ["eval", "--resume", run_id, "--db", c.db]


def _other_given(c: Ctx) -> list:
    run_id = c.interrupted(c.ckpt)
    other = tiny_denoiser(c.root / "other.safetensors", seed=2)
    return ["eval", "--resume", run_id, "--db", c.db, "--denoiser", other]


def _shipped_changed(c: Ctx) -> list:
    shipped = tiny_denoiser(c.root / "shipped.safetensors")
    c.monkeypatch.setitem(weights.DENOISERS, weights.DEFAULT_DENOISER, shipped)
    run_id = c.interrupted(None)
    tiny_denoiser(shipped, seed=3)  # a new release of the shipped weights
    return ["eval", "--resume", run_id, "--db", c.db]


def _still_playing(c: Ctx) -> list:
    """A run whose claim belongs to a live process (here: pytest's parent process)."""
    run_id = c.interrupted(c.ckpt)
    owner = registry_mod.owner_token() | {"pid": os.getppid(),
                                          "start": registry_mod._start_time(os.getppid())}
    conn = connect(c.db)
    with conn:
        conn.execute("INSERT INTO difftetris_meta (key, value) VALUES (?, ?)",
                     [f"owner:{run_id}", registry_mod.canonical_json(owner)])
    conn.close()
    return ["eval", "--resume", run_id, "--db", c.db]


def _empty_registry(c: Ctx) -> Path:
    registry_mod.Registry(c.db).close()  # our schema, no run
    return c.db


def registry_runs(db: Path) -> list[tuple] | None:
    """Every runs row of a registry file, or None where ``db`` is not one."""
    if not db.is_file():
        return None
    try:
        conn = sqlite3.connect(f"file:{db}?mode=ro", uri=True)
        try:
            return [tuple(r) for r in conn.execute("SELECT * FROM runs ORDER BY rowid")]
        finally:
            conn.close()
    except sqlite3.Error:
        return None


def _no_shipped_critic(c: Ctx) -> list:
    """``--rerank dqn`` without ``--dqn`` where no critic was shipped: the shipped name
    points at a file that does not exist (the real shipped file is left alone)."""
    c.monkeypatch.setitem(weights.CRITICS, weights.DEFAULT_DQN, c.root / "dqn.safetensors")
    return _good(c, "--rerank", "dqn")


def _has_command(name: str) -> bool:
    return name in typer.main.get_command(app).commands


def _has_dqn() -> bool:
    import importlib.util

    return importlib.util.find_spec("difftetris_cli.planning.critic") is not None


# (id, builder(ctx) -> argv, words the message must contain, skip reason or None)
BAD: list[tuple[str, Callable[[Ctx], list], tuple[str, ...], str | None]] = [
    ("K-0", lambda c: _good(c, "--K", "0"), ("--K",), None),
    ("H-0", lambda c: _good(c, "--H", "0"), ("--H",), None),
    ("H-above-horizon", lambda c: _good(c, "--H", "5"), ("--H 5", "horizon 4"), None),
    ("rerank-unknown", lambda c: _good(c, "--rerank", "best"), ("--rerank", "best"), None),
    ("constraint-unknown", lambda c: _good(c, "--constraint", "soft"), ("--constraint",),
     None),
    ("seed-negative", lambda c: _good(c, "--seed", "-1"), ("--seed",), None),
    ("workers-negative", lambda c: _good(c, "--workers", "-1"), ("--workers",), None),
    ("threads-0", lambda c: _good(c, "--threads", "0"), ("--threads",), None),
    ("denoiser-missing", lambda c: _good(c, "--denoiser", c.root / "nope.safetensors"),
     ("does not exist",), None),
    ("denoiser-truncated",
     lambda c: _good(c, "--denoiser", truncated_copy(c.ckpt, c.root / "half.safetensors")),
     ("half.safetensors",), None),
    ("denoiser-foreign-safetensors",
     lambda c: _good(c, "--denoiser", foreign_safetensors(c.root / "f.safetensors")),
     ("not a DiffTetris denoiser",), None),
    ("denoiser-is-a-critic",
     lambda c: _good(c, "--denoiser", foreign_safetensors(c.root / "q.safetensors", "dqn")),
     ("kind: dqn",), None),
    ("denoiser-text-file", lambda c: _good(c, "--denoiser", _text(c, "notes.safetensors")),
     ("not a safetensors file",), None),
    ("denoiser-directory", lambda c: _good(c, "--denoiser", c.root), ("directory",), None),
    ("rerank-dqn-critic-missing",
     lambda c: _good(c, "--rerank", "dqn", "--dqn", c.root / "nope.safetensors"),
     ("critic", "does not exist"), None),
    ("rerank-dqn-no-shipped-critic", _no_shipped_critic,
     ("critic", "does not exist", "train-dqn", "--dqn PATH"), None),
    ("rerank-hybrid-critic-text-file",
     lambda c: _good(c, "--rerank", "hybrid", "--dqn", _text(c, "q.safetensors")),
     ("critic",), None if _has_dqn() else "dqn.py not written yet"),
    ("planner-dqn-critic-is-a-denoiser",
     lambda c: ["eval", "--planner", "dqn", "--dqn", c.ckpt, "--db", c.db],
     ("critic", "denoiser"), None if _has_dqn() else "dqn.py not written yet"),
    ("rerank-dqn-critic-truncated",
     lambda c: _good(c, "--rerank", "dqn", "--dqn",
                     truncated_copy(c.ckpt, c.root / "half.safetensors")),
     ("critic",), None if _has_dqn() else "dqn.py not written yet"),
    ("resume-unknown-id",
     lambda c: (c.registry(), ["eval", "--resume", "eval-nope", "--db", c.db])[1],
     ("eval-nope",), None),
    ("resume-complete-run",
     lambda c: (c.registry(), ["eval", "--resume", run_ids(c.db)[0], "--db", c.db])[1],
     ("already complete",), None),
    ("resume-no-registry", lambda c: ["eval", "--resume", "eval-nope", "--db", c.db],
     ("does not exist",), None),
    ("resume-checkpoint-changed", _changed, ("changed since run", "refusing to resume"), None),
    ("resume-shipped-checkpoint-changed", _shipped_changed,
     ("the shipped denoiser", "refusing to resume"), None),
    ("resume-checkpoint-deleted", _deleted, ("no longer exists", "--denoiser"), None),
    ("resume-other-checkpoint-given", _other_given, ("is not the one run",), None),
    ("resume-run-still-playing", _still_playing, ("being played right now",), None),
    ("db-directory", lambda c: (c.db.mkdir(), _good(c))[1], ("directory",), None),
    ("db-text-file", lambda c: (_text(c, "runs.db"), _good(c))[1], ("not an SQLite",), None),
    ("db-foreign-sqlite", lambda c: (_foreign_sqlite(c), _good(c))[1],
     ("not a DiffTetris registry", "users"), None),
    ("db-folder-missing",
     lambda c: ["eval", "--planner", "expert", "--db", c.root / "nope" / "runs.db"],
     ("does not exist",), None),
    *[(f"{cmd}-{kind}", build, (), None if _has_command(cmd) else f"no `{cmd}` command yet")
      for cmd in ("report", "regret")
      for kind, build in (
          ("no-registry", lambda c, cmd=cmd: [cmd, "--db", c.db]),
          ("zero-byte-file", lambda c, cmd=cmd: (c.db.touch(), [cmd, "--db", c.db])[1]),
          ("empty-registry", lambda c, cmd=cmd: (_empty_registry(c), [cmd, "--db", c.db])[1]),
      )],
]


@pytest.fixture(scope="module")
def template(tmp_path_factory) -> Path:
    db = tmp_path_factory.mktemp("template") / "runs.db"
    from difftetris_cli.cli import main

    main(["eval", "--planner", "expert", "--episodes", "1", "--max-steps", "5", "--db",
          str(db)])
    return db


@pytest.mark.parametrize("name,build,words,skip", BAD, ids=[b[0] for b in BAD])
def test_bad_input_one_line_exit_2_nothing_written(name, build, words, skip, tmp_path,
                                                   template, capsys, monkeypatch):
    if skip:
        pytest.skip(skip)
    ctx = Ctx(tmp_path, tiny_denoiser(tmp_path / "tiny.safetensors"), tmp_path / "runs.db",
              template, capsys, monkeypatch)
    argv = build(ctx)
    before = snapshot(tmp_path)
    runs_before = registry_runs(ctx.db)
    code, out, err = run_cli(argv, capsys)
    assert code == 2, err
    lines = err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("Error: "), err
    assert "Traceback" not in err and out == ""
    for word in words:
        assert word in lines[0], lines[0]
    assert snapshot(tmp_path) == before  # no new file, every byte of the registry the same
    assert registry_runs(ctx.db) == runs_before  # no run row added or changed
