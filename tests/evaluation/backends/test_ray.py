"""``eval --backend ray`` (docs/cluster.md): the same records as the local pool, a killed
worker retried, a killed driver resumed, Ctrl-C marked ``interrupted``, and one-line
errors that write nothing.

One local Ray instance (2 CPUs) serves the module. Its jobs run a worker setup hook
(``fault_hook``) that does nothing until a test creates its ``arm`` file: then the next
worker to reach its 5th decision claims the file and ends its process with
``os._exit`` (a killed worker, mid-episode). Episodes are tiny (untrained horizon-4
denoiser, K = 8, H = 3, at most 30 placements).
"""

from __future__ import annotations

import hashlib
import json
import logging
import os
import signal
import socket
import sqlite3
import subprocess
import sys
import time
from pathlib import Path
from types import SimpleNamespace

import pytest
from helpers import (
    emulate_crash,
    local_reference,
    records,
    run_cli,
    run_ids,
    run_row,
    small_eval_args,
    snapshot,
    tiny_denoiser,
)

ray = pytest.importorskip("ray")

from difftetris_cli.evaluation.backends import ray as ray_backend  # noqa: E402  (after the skip)
from difftetris_cli.evaluation.config import EvalConfig  # noqa: E402

EPISODES = 4
KILL_AT_DECISION = 5


def eval_args(ckpt: Path, db: Path, *extra: str) -> list[str]:
    return small_eval_args(ckpt, db, "ray", EPISODES, 7, *extra)


def fault_hook(arm: str, fired: str, always: str, after: int = KILL_AT_DECISION):
    """A Ray ``worker_process_setup_hook`` (pickled by value: a closure): wraps the
    planner so that, while ``arm`` exists, the first worker past its ``after``-th
    decision renames it to ``fired`` and ends its process; while ``always`` exists,
    every worker ends there."""

    def hook() -> None:
        import os

        from difftetris_cli.planning.maskgit import planner as diffusion

        plan = diffusion.DiffusionPlanner.plan
        seen = [0]

        def plan_or_die(self, state):
            seen[0] += 1
            if seen[0] >= after and os.path.exists(always):
                os._exit(1)
            if seen[0] >= after and os.path.exists(arm):
                try:
                    os.rename(arm, fired)  # one worker wins the claim
                except OSError:
                    pass
                else:
                    os._exit(1)
            return plan(self, state)

        diffusion.DiffusionPlanner.plan = plan_or_die

    return hook


@pytest.fixture(scope="module")
def cluster(tmp_path_factory):
    """One new local Ray instance for the module, never a cluster that ``ray start`` left
    running (the backend reuses this connection)."""
    folder = tmp_path_factory.mktemp("ray-hook")
    hooks = SimpleNamespace(arm=folder / "arm", fired=folder / "fired",
                            always=folder / "always")
    if ray.is_initialized():
        ray.shutdown()
    ray.init(address="local", num_cpus=2, include_dashboard=False, log_to_driver=False,
             logging_level=logging.WARNING,
             runtime_env={"worker_process_setup_hook":
                          fault_hook(str(hooks.arm), str(hooks.fired),
                                     str(hooks.always))})
    yield hooks
    ray.shutdown()


@pytest.fixture(scope="module")
def reference(ckpt, tmp_path_factory):
    """One uninterrupted local run (this process, --workers 1): what every run must equal."""
    db = tmp_path_factory.mktemp("reference") / "runs.db"
    run_id, eps, decs = local_reference(eval_args(ckpt, db), db, EPISODES)
    return SimpleNamespace(records=(eps, decs), hash=run_row(db, run_id)["config_hash"])


def finished(db: Path) -> int:
    conn = sqlite3.connect(f"file:{db}?mode=ro", uri=True, timeout=5)
    try:
        return conn.execute("SELECT COUNT(*) FROM episodes").fetchone()[0]
    except sqlite3.Error:
        return 0
    finally:
        conn.close()


def wait_for_free_cpus(expected: float = 2.0, within_s: float = 30.0) -> None:
    """The run's actors are gone once the cluster's CPUs are all free again."""
    deadline = time.monotonic() + within_s
    while ray.available_resources().get("CPU", 0) < expected:
        assert time.monotonic() < deadline, ray.available_resources()
        time.sleep(0.1)


# ============================================================================ records
def test_ray_gives_the_records_of_a_local_run(cluster, ckpt, reference, tmp_path, capsys):
    db = tmp_path / "runs.db"
    code, out, err = run_cli(eval_args(ckpt, db, "--backend", "ray", "--workers", "2"), capsys)
    assert code == 0, err
    (run_id,) = run_ids(db)
    row = run_row(db, run_id)
    assert row["status"] == "complete" and json.loads(out)["episodes"] == EPISODES
    assert records(db, run_id) == reference.records  # every column but latency and run id
    assert row["config_hash"] == reference.hash  # backend and address are execution-only
    assert json.loads(row["config"])["backend"] == "ray"
    wait_for_free_cpus()  # the actors were ended with the run


def test_workers_zero_means_every_cluster_cpu(cluster):
    cfg = EvalConfig(backend="ray", workers=0)
    slots = ray_backend.connect(cfg)
    assert slots == 2  # ray.init(num_cpus=2), one torch thread a worker
    assert ray_backend.resolve_ray_workers(cfg, slots, episodes=10) == 2
    assert ray_backend.resolve_ray_workers(cfg, slots, episodes=1) == 1
    assert ray_backend.connect(EvalConfig(backend="ray", threads=2)) == 1


def test_more_workers_than_cpus_are_capped_with_a_warning(cluster, capsys):
    cfg = EvalConfig(backend="ray", workers=5)
    assert ray_backend.resolve_ray_workers(cfg, 2, episodes=10) == 2
    assert "using 2 workers" in capsys.readouterr().err


# ============================================================================ faults
def test_a_killed_worker_is_retried_and_the_records_are_identical(cluster, ckpt, reference,
                                                                  tmp_path, capsys):
    db = tmp_path / "runs.db"
    cluster.arm.touch()
    try:
        code, out, err = run_cli(eval_args(ckpt, db, "--backend", "ray", "--workers", "2"),
                                 capsys)
    finally:
        cluster.arm.unlink(missing_ok=True)
    assert cluster.fired.exists(), "no worker was killed"  # the hook ended one process
    cluster.fired.unlink()
    assert code == 0, err
    assert json.loads(out)["episodes"] == EPISODES  # Ray's fault messages went to stderr
    (run_id,) = run_ids(db)
    assert run_row(db, run_id)["status"] == "complete"
    assert records(db, run_id) == reference.records  # the lost attempt left nothing behind


def test_a_worker_that_keeps_dying_fails_the_run_in_one_line(cluster, ckpt, tmp_path,
                                                              capsys):
    db = tmp_path / "runs.db"
    cluster.always.touch()
    try:
        code, out, err = run_cli(eval_args(ckpt, db, "--backend", "ray", "--workers", "1"),
                                 capsys)
    finally:
        cluster.always.unlink()
    (run_id,) = run_ids(db)
    err = "\n".join(ln for ln in err.splitlines() if ln.startswith("Error"))
    one_line_error(code, out, err, "died", f"--resume {run_id}")
    assert run_row(db, run_id)["status"] == "failed"
    assert finished(db) == 0
    wait_for_free_cpus()


def test_checkpoint_bytes_are_checked_on_arrival(cluster, ckpt):
    cfg = EvalConfig(denoiser=str(ckpt), denoiser_sha256="0" * 64, K=8, H=3)
    worker = ray_backend.EpisodeWorker(cfg.to_dict(), 1)  # the actor's body, in process
    with pytest.raises(ray_backend.CheckpointTransferError, match="sha256"):
        worker._build({"denoiser": [ray.put(ckpt.read_bytes())]})
    cfg.denoiser_sha256 = hashlib.sha256(ckpt.read_bytes()).hexdigest()
    worker = ray_backend.EpisodeWorker(cfg.to_dict(), 1)
    assert worker._build({"denoiser": [ray.put(ckpt.read_bytes())]}) is not None


@pytest.fixture(scope="module")
def other_model(tmp_path_factory) -> bytes:
    """The bytes of another valid checkpoint (other weights): what a corrupted transfer
    that still loads would hand a worker."""
    return tiny_denoiser(tmp_path_factory.mktemp("other") / "other.safetensors",
                         seed=1).read_bytes()


def test_the_worker_hashes_the_bytes_that_arrived_not_its_local_file(cluster, ckpt,
                                                                    other_model):
    """The run's sha256 is right and the worker's local file (``cfg.denoiser``) has it,
    but the bytes from the object store are another model's: refused."""
    digest = hashlib.sha256(ckpt.read_bytes()).hexdigest()
    cfg = EvalConfig(denoiser=str(ckpt), denoiser_sha256=digest, K=8, H=3)
    worker = ray_backend.EpisodeWorker(cfg.to_dict(), 1)
    with pytest.raises(ray_backend.CheckpointTransferError, match="arrived on a Ray worker"):
        worker._build({"denoiser": [ray.put(other_model)]})
    assert worker.planner is None


def test_corrupted_checkpoint_bytes_stop_the_run_in_one_line(cluster, ckpt, other_model,
                                                             tmp_path, capsys, monkeypatch):
    """The same through the real path: the driver's object store hands the actors other
    bytes under the run's sha256; the actor refuses and the run fails in one line."""
    real_put = ray_backend.put_checkpoints

    def put_other_bytes(ray_module, cfg):
        blobs = real_put(ray_module, cfg)  # the driver's own check passes
        return {**blobs, "denoiser": [ray_module.put(other_model)]}

    monkeypatch.setattr(ray_backend, "put_checkpoints", put_other_bytes)
    db = tmp_path / "runs.db"
    code, out, err = run_cli(eval_args(ckpt, db, "--backend", "ray", "--workers", "1"), capsys)
    monkeypatch.undo()
    errors = [ln for ln in err.splitlines() if ln.startswith("Error")]
    assert code == 2 and out == "" and "Traceback" not in err, err
    assert len(errors) == 1 and "arrived on a Ray worker" in errors[0], err
    (run_id,) = run_ids(db)
    assert run_row(db, run_id)["status"] == "failed" and finished(db) == 0
    wait_for_free_cpus()


def test_resume_after_a_driver_crash_with_ray(cluster, ckpt, reference, tmp_path, capsys):
    db = tmp_path / "runs.db"
    assert run_cli(eval_args(ckpt, db), capsys)[0] == 0
    (run_id,) = run_ids(db)
    emulate_crash(db, run_id, keep=1)
    code, _, err = run_cli(["eval", "--resume", run_id, "--db", db, "--backend", "ray",
                            "--workers", "2"], capsys)
    assert code == 0, err
    assert "Warning" not in err  # --backend/--workers are taken, not "ignored"
    assert run_row(db, run_id)["status"] == "complete"
    assert records(db, run_id) == reference.records
    assert json.loads(run_row(db, run_id)["config"])["backend"] == "local"  # as recorded


# The driver as its own process: joins the module's cluster with a job that slows every
# decision (so the kill lands mid-run), then runs the CLI.
DRIVER = """
import logging, sys
import ray
from difftetris_cli.cli import main

def slow():
    import time
    from difftetris_cli.planning.maskgit import planner as diffusion
    plan = diffusion.DiffusionPlanner.plan
    def slow_plan(self, state):
        time.sleep(0.05)
        return plan(self, state)
    diffusion.DiffusionPlanner.plan = slow_plan

ray.init(address=sys.argv[1], log_to_driver=False, logging_level=logging.WARNING,
         runtime_env={"worker_process_setup_hook": slow})
main(sys.argv[2:])
"""


def test_a_killed_driver_is_resumed_with_ray(cluster, ckpt, reference, tmp_path, capsys):
    db = tmp_path / "runs.db"
    address = ray.get_runtime_context().gcs_address
    argv = eval_args(ckpt, db, "--backend", "ray", "--workers", "2")
    proc = subprocess.Popen([sys.executable, "-c", DRIVER, address, *argv],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        deadline = time.monotonic() + 90
        while not (db.exists() and finished(db) >= 1):
            assert proc.poll() is None, f"the driver ended before the kill: {proc.communicate()}"
            assert time.monotonic() < deadline, "no finished episode in 90 s"
            time.sleep(0.02)
        proc.send_signal(signal.SIGKILL)
        proc.communicate(timeout=30)
    finally:
        proc.kill()
        proc.wait()
    (run_id,) = run_ids(db)
    assert 1 <= finished(db) < EPISODES
    assert run_row(db, run_id)["status"] == "running"  # what a SIGKILL leaves
    code, _, err = run_cli(["eval", "--resume", run_id, "--db", db, "--backend", "ray"], capsys)
    assert code == 0, err
    assert run_row(db, run_id)["status"] == "complete"
    assert records(db, run_id) == reference.records


def test_ctrl_c_cancels_the_episodes_and_marks_the_run_interrupted(cluster, ckpt, reference,
                                                                  tmp_path, capsys,
                                                                  monkeypatch):
    """Ctrl-C arrives while the driver waits, after the first episode is written."""
    real_wait, got = ray.wait, []

    def wait_then_ctrl_c(refs, **kwargs):
        if got:
            raise KeyboardInterrupt
        done, rest = real_wait(refs, **kwargs)
        got.extend(done)
        return done, rest

    db = tmp_path / "runs.db"
    monkeypatch.setattr(ray, "wait", wait_then_ctrl_c)
    code, _, err = run_cli(eval_args(ckpt, db, "--backend", "ray", "--workers", "2"), capsys)
    monkeypatch.undo()
    (run_id,) = run_ids(db)
    assert code == 130, err
    assert run_row(db, run_id)["status"] == "interrupted"
    assert 1 <= finished(db) < EPISODES
    assert f"--resume {run_id} --db {db} --backend ray" in err and "Traceback" not in err
    wait_for_free_cpus()  # the outstanding episodes' actors were ended
    code, _, err = run_cli(["eval", "--resume", run_id, "--db", db, "--backend", "ray"], capsys)
    assert code == 0, err
    assert run_row(db, run_id)["status"] == "complete"
    assert records(db, run_id) == reference.records


# ============================================================================ bad input
@pytest.fixture
def registry_db(tmp_path, capsys) -> Path:
    """A registry holding one complete run (so "unchanged" means something)."""
    db = tmp_path / "runs.db"
    assert run_cli(["eval", "--planner", "expert", "--episodes", "1", "--max-steps", "5",
                    "--db", db], capsys)[0] == 0
    return db


@pytest.fixture(params=["fresh", "connected"])
def ray_state(request, monkeypatch) -> str:
    """The Ray connection a test runs in, whatever ran before it (the module's cluster
    may or may not be up yet): ``fresh``, a process that has not joined a cluster (and
    whose ``ray.init`` must not be reached: an address is refused before it), or
    ``connected``, one already on the module's cluster (``cluster``)."""
    if request.param == "connected":
        request.getfixturevalue("cluster")
        assert ray.is_initialized()
    else:
        def init(*args, **kwargs):
            raise AssertionError("ray.init was reached")

        monkeypatch.setattr(ray, "is_initialized", lambda: False)
        monkeypatch.setattr(ray, "init", init)
    return request.param


def one_line_error(code: int, out: str, err: str, *words: str) -> None:
    assert code == 2, err
    lines = err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("Error: "), err
    assert out == "" and "Traceback" not in err
    for word in words:
        assert word in lines[0], lines[0]


@pytest.mark.parametrize("extra,words", [
    (["--backend", "spark"], ("--backend", "local, ray", "spark")),
    (["--backend", "ray", "--address", "127.0.0.1:1"], ("cannot reach", "127.0.0.1:1")),
    (["--backend", "ray", "--address", "not a host:port"], ("not a Ray address",)),
    (["--address", "127.0.0.1:6379"], ("--address", "needs --backend ray")),
], ids=["unknown-backend", "unreachable-address", "bad-address", "address-without-ray"])
def test_bad_backend_input_one_line_exit_2_registry_unchanged(extra, words, ckpt, registry_db,
                                                              tmp_path, capsys, ray_state):
    before = snapshot(tmp_path)
    one_line_error(*run_cli(eval_args(ckpt, registry_db, *extra), capsys), *words)
    assert snapshot(tmp_path) == before  # not one byte of the registry changed
    fresh = tmp_path / "fresh.db"
    one_line_error(*run_cli(eval_args(ckpt, fresh, *extra), capsys), *words)
    assert not fresh.exists()  # and no registry was created


def test_resume_onto_an_unreachable_cluster_changes_nothing(ckpt, tmp_path, capsys, ray_state):
    db = tmp_path / "runs.db"
    assert run_cli(eval_args(ckpt, db), capsys)[0] == 0
    (run_id,) = run_ids(db)
    emulate_crash(db, run_id, keep=1)
    before = snapshot(tmp_path)
    one_line_error(*run_cli(["eval", "--resume", run_id, "--db", db, "--backend", "ray",
                             "--address", "127.0.0.1:1"], capsys), "cannot reach")
    assert snapshot(tmp_path) == before


def test_more_threads_than_any_node_has(cluster, ckpt, tmp_path, capsys):
    db = tmp_path / "runs.db"
    one_line_error(*run_cli(eval_args(ckpt, db, "--backend", "ray", "--threads", "3"),
                            capsys), "--threads 3")
    assert not db.exists()


def test_ray_not_installed_says_how_to_install_it(ckpt, tmp_path, capsys, monkeypatch):
    monkeypatch.setitem(sys.modules, "ray", None)  # `import ray` raises ImportError
    db = tmp_path / "runs.db"
    one_line_error(*run_cli(eval_args(ckpt, db, "--backend", "ray"), capsys),
                   "pip install -e '.[ray]'")
    assert not db.exists()


def closed_port() -> int:
    """A local TCP port that nothing listens on (bound, then released)."""
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


# ``eval`` in a fresh process, once per case of argv[1] (a JSON list of [environment
# changes, argv]), with two of Ray's functions replaced: ``ray.init`` ends the command
# (a run that would join the cluster fails at once instead of retrying for minutes), and
# the search for Ray processes on this machine finds none (other Ray instances here must
# not decide where ``auto`` leads). Prints, per case: exit code, stdout, stderr, seconds.
BEFORE_INIT = """
import contextlib, io, json, os, sys, time
import ray
from ray._private import services

def init(*args, **kwargs):
    sys.exit("ray.init was called")

def no_ray_processes():
    return frozenset()

no_ray_processes.cache_clear = lambda: None  # as Ray's (cached) search has
ray.init = init
services.find_gcs_addresses = no_ray_processes
from difftetris_cli.cli import main

results = []
for env, argv in json.loads(sys.argv[1]):
    os.environ.pop("RAY_ADDRESS", None)
    os.environ.update(env)
    out, err, start = io.StringIO(), io.StringIO(), time.monotonic()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        try:
            main(argv)
            code = 0
        except SystemExit as exc:
            code = exc.code if isinstance(exc.code, int) else repr(exc.code)
    results.append([code, out.getvalue(), err.getvalue(), time.monotonic() - start])
print(json.dumps(results))
"""


def test_an_unreachable_cluster_is_refused_before_ray_init_from_every_source(ckpt, tmp_path):
    """Wherever the address comes from (``--address``, ``$RAY_ADDRESS``, ``auto``, the
    address file ``ray start`` leaves, here one whose cluster is gone): one line, exit
    2, in seconds, before ``ray.init``, and nothing written."""
    address = f"127.0.0.1:{closed_port()}"
    empty, stale = tmp_path / "empty", tmp_path / "stale"  # $RAY_TMPDIR: the address file
    for tmp in (empty, stale):
        (tmp / "ray").mkdir(parents=True)
    (stale / "ray" / "ray_current_cluster").write_text(address + "\n")
    unreachable = ("cannot reach", address)
    cases = {  # source: (environment, extra eval options, words of the error)
        "--address": ({}, ["--address", address], (*unreachable, "check --address")),
        "RAY_ADDRESS": ({"RAY_ADDRESS": address}, [],
                        (*unreachable, "RAY_ADDRESS environment variable")),
        "auto + RAY_ADDRESS": ({"RAY_ADDRESS": address}, ["--address", "auto"],
                               (*unreachable, "RAY_ADDRESS environment variable")),
        "auto + address file": ({}, ["--address", "auto"],
                                (*unreachable, "ray_current_cluster", "ray stop")),
        "address file": ({}, [], (*unreachable, "ray_current_cluster", "ray stop")),
        "auto + nothing": ({}, ["--address", "auto"],
                           ("--address auto", "no running Ray cluster", "ray start --head")),
    }
    runs = []
    for source, (env, extra, _) in cases.items():
        tmp = stale if "file" in source else empty
        db = tmp_path / source.replace(" ", "") / "runs.db"
        db.parent.mkdir()
        runs.append([env | {"RAY_TMPDIR": str(tmp)},
                     [str(a) for a in eval_args(ckpt, db, "--backend", "ray", *extra)]])
    proc = subprocess.run([sys.executable, "-c", BEFORE_INIT, json.dumps(runs)],
                          capture_output=True, text=True, timeout=180)
    assert proc.returncode == 0, proc.stderr[-2000:]
    results = json.loads(proc.stdout.strip().splitlines()[-1])
    for (source, (_, _, words)), (code, out, err, seconds), (_, argv) in zip(
            cases.items(), results, runs, strict=True):
        try:
            one_line_error(code, out, err, *words)
        except AssertionError as exc:
            raise AssertionError(f"{source}: {exc}") from None
        assert seconds < 15, (source, seconds)  # the planner's load included
        db = Path(argv[argv.index("--db") + 1])
        assert list(db.parent.iterdir()) == [], source  # no registry file, so no run row


def test_unreachable_address_in_a_fresh_process_fails_fast(ckpt, tmp_path):
    """The real command, no Ray started and nothing replaced, the address from
    ``$RAY_ADDRESS``: refused in seconds (ray.init would retry for minutes)."""
    db = tmp_path / "runs.db"
    start = time.monotonic()
    proc = subprocess.run([sys.executable, "-m", "difftetris_cli", *eval_args(
        ckpt, db, "--backend", "ray")], capture_output=True, text=True, timeout=120,
        env=os.environ | {"RAY_ADDRESS": f"127.0.0.1:{closed_port()}"})
    one_line_error(proc.returncode, proc.stdout, proc.stderr, "cannot reach", "RAY_ADDRESS")
    assert time.monotonic() - start < 60 and not db.exists()
