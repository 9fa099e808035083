"""``eval --backend ray`` on a cluster of several nodes on this machine
(``ray.cluster_utils.Cluster``: a head with 1 CPU, worker nodes added by the tests) when
a worker node is lost mid-run:

* with a worker left on the head, the run goes on, plays the lost episode again and
  records exactly what a local run of the same config records;
* with no worker left (its node stopped), it fails in one line that keeps the finished
  episodes and names the resume command, and the resume (on the head, one thread a
  worker) completes it, identically.

Ray's default health checks are kept: after a SIGKILL the driver first finds the lost
worker unreachable (``ActorUnavailableError``) and learns seconds later that its node
is gone, the path a real cluster takes; a stopped node is known gone at once.
"""

from __future__ import annotations

import json
import logging
import sqlite3
import time
from pathlib import Path
from types import SimpleNamespace

import pytest
from helpers import (
    local_reference,
    records,
    run_cli,
    run_ids,
    small_eval_args,
)

ray = pytest.importorskip("ray")

from ray.cluster_utils import Cluster  # noqa: E402  (after the skip)

EPISODES = 4
PAUSE_S = 0.2
"""The pause before each decision on a node named in the ``slow`` file (30 decisions an
episode), so that its worker is surely mid-episode when the head's worker finishes one."""
WITHIN_S = 120
"""How long after the node's loss the run must have ended (a hang fails the test)."""


def eval_args(ckpt: Path, db: Path, *extra: str) -> list[str]:
    return small_eval_args(ckpt, db, "nodes", EPISODES, 11, *extra)


def slow_nodes(listing: str, pause_s: float):
    """A Ray ``worker_process_setup_hook`` (pickled by value: a closure): a worker process
    that starts on a node whose id is a line of the file ``listing`` waits ``pause_s``
    before each decision (the decisions are unchanged)."""

    def hook() -> None:
        import time
        from pathlib import Path

        import ray

        from difftetris_cli.planning.maskgit import planner as diffusion

        path = Path(listing)
        slow = path.read_text().split() if path.exists() else []
        if ray.get_runtime_context().get_node_id() not in slow:
            return
        plan = diffusion.DiffusionPlanner.plan

        def slow_plan(self, state):
            time.sleep(pause_s)
            return plan(self, state)

        diffusion.DiffusionPlanner.plan = slow_plan

    return hook


@pytest.fixture(scope="module")
def cluster(tmp_path_factory):
    """A head node with 1 CPU, where this process (the driver) connects."""
    if ray.is_initialized():
        ray.shutdown()
    slow = tmp_path_factory.mktemp("ray-nodes") / "slow"
    cluster = Cluster(initialize_head=True, head_node_args={"num_cpus": 1})
    ray.init(address=cluster.address, log_to_driver=False, logging_level=logging.WARNING,
             runtime_env={"worker_process_setup_hook": slow_nodes(str(slow), PAUSE_S)})
    try:
        yield SimpleNamespace(cluster=cluster, slow=slow)
    finally:
        ray.shutdown()
        cluster.shutdown()


@pytest.fixture(scope="module")
def reference(ckpt, tmp_path_factory):
    """The records of a local run of the same config (this process, one worker)."""
    db = tmp_path_factory.mktemp("local") / "runs.db"
    _, eps, decs = local_reference(eval_args(ckpt, db), db, EPISODES)
    return eps, decs


def add_node(cluster, cpus: int):
    node = cluster.cluster.add_node(num_cpus=cpus)
    cluster.cluster.wait_for_nodes()
    return node


def lose_after_first_episode(monkeypatch, cluster, node, kill: bool) -> list[float]:
    """Patch ``ray.wait`` (the driver's only wait) so that once the run's first episode
    came back, ``node`` goes: its processes killed (``kill``), or stopped as ``ray stop``
    stops them (the node then says goodbye to the cluster). Returns the list that gets
    the time of the loss."""
    real_wait, seen, removed = ray.wait, [], []

    def wait_then_lose_the_node(refs, **kwargs):
        if seen and not removed:
            cluster.cluster.remove_node(node, allow_graceful=not kill)
            removed.append(time.monotonic())
        if removed and time.monotonic() - removed[0] > WITHIN_S:
            raise AssertionError(f"the run still waits {WITHIN_S} s after losing the node")
        done, rest = real_wait(refs, **kwargs)
        seen.extend(done)
        return done, rest

    monkeypatch.setattr(ray, "wait", wait_then_lose_the_node)
    return removed


def status(db: Path, run_id: str) -> str:
    conn = sqlite3.connect(db)
    try:
        return conn.execute("SELECT status FROM runs WHERE run_id = ?", [run_id]).fetchone()[0]
    finally:
        conn.close()


def test_a_lost_node_mid_run_is_played_again_with_identical_records(cluster, ckpt, reference,
                                                                    tmp_path, capsys,
                                                                    monkeypatch):
    node = add_node(cluster, cpus=1)  # one worker here, one on the head
    cluster.slow.write_text(node.node_id)
    try:
        removed = lose_after_first_episode(monkeypatch, cluster, node, kill=True)
        db = tmp_path / "ray.db"
        code, out, err = run_cli(eval_args(ckpt, db, "--backend", "ray", "--workers", "2"),
                                 capsys)
        monkeypatch.undo()
    finally:
        cluster.slow.unlink()
    assert removed, "the node was not removed"
    assert code == 0, err
    assert "did not come back from its Ray worker" in err  # lost, then played again
    assert json.loads(out)["episodes"] == EPISODES
    (run_id,) = run_ids(db)
    assert status(db, run_id) == "complete"
    assert records(db, run_id) == reference  # nothing of the lost attempt was kept


def test_losing_every_worker_fails_in_one_line_and_resumes_identically(cluster, ckpt,
                                                                      reference, tmp_path,
                                                                      capsys, monkeypatch):
    node = add_node(cluster, cpus=2)  # --threads 2: the only node that holds a worker
    removed = lose_after_first_episode(monkeypatch, cluster, node, kill=False)
    db = tmp_path / "ray.db"
    code, out, err = run_cli(eval_args(ckpt, db, "--backend", "ray", "--threads", "2"),
                             capsys)
    monkeypatch.undo()
    assert removed, "the node was not removed"
    (run_id,) = run_ids(db)
    errors = [ln for ln in err.splitlines() if ln.startswith("Error")]
    assert code == 2 and out == "" and "Traceback" not in err, err
    assert len(errors) == 1 and "every Ray worker was lost" in errors[0], err
    assert f"--resume {run_id}" in errors[0] and "(marked 'failed')" in errors[0]
    assert status(db, run_id) == "failed"
    eps, _ = records(db, run_id)
    assert 1 <= len(eps) < EPISODES  # the finished episodes are kept
    assert eps == reference[0][:len(eps)]

    # the head's CPU holds a worker of one thread (--threads is not in the config's hash)
    code, out, err = run_cli(["eval", "--resume", run_id, "--db", db, "--backend", "ray",
                              "--threads", "1"], capsys)
    assert code == 0, err
    assert status(db, run_id) == "complete"
    assert records(db, run_id) == reference


def test_a_lost_worker_is_replaced_on_a_node_that_is_left(cluster, ckpt, reference,
                                                          tmp_path, capsys, monkeypatch):
    """One worker of 2 threads, on the only node that holds one; once its first episode
    came back, a second such node joins and the first is stopped: a new worker starts
    on the node that is left and plays the rest (without it the run failed with every
    worker lost)."""
    first = add_node(cluster, cpus=2)
    cluster.slow.write_text(first.node_id)  # surely mid-episode when it goes
    real_wait, seen, swapped = ray.wait, [], []

    def wait_then_swap_the_nodes(refs, **kwargs):
        if seen and not swapped:
            swapped.append(add_node(cluster, cpus=2))
            cluster.cluster.remove_node(first, allow_graceful=True)
        done, rest = real_wait(refs, **kwargs)
        seen.extend(done)
        return done, rest

    monkeypatch.setattr(ray, "wait", wait_then_swap_the_nodes)
    try:
        db = tmp_path / "ray.db"
        code, out, err = run_cli(eval_args(ckpt, db, "--backend", "ray", "--threads", "2",
                                           "--workers", "1"), capsys)
        monkeypatch.undo()
    finally:
        cluster.slow.unlink()
        for node in swapped:
            cluster.cluster.remove_node(node)
    assert swapped, "the nodes were not swapped"
    assert code == 0, err
    assert f"a new one starts on node {swapped[0].node_id[:12]}" in err
    (run_id,) = run_ids(db)
    assert status(db, run_id) == "complete"
    assert records(db, run_id) == reference
