"""``difftetris eval --backend ray``: the episodes of a run played by Ray actors.

The driver (the ``eval`` process) stays the only writer of the registry. It puts the
checkpoints' bytes in Ray's object store once, starts ``--workers`` actors (one CPU per
torch thread each) and hands every actor one episode at a time; ``ray.wait`` streams the
finished episodes back in whatever order they end, and each is written exactly as the
local pool writes it: its decisions and its ``episodes`` row in one transaction.

* **Actors, not tasks**: an actor keeps its planner (the loaded networks) from one
  episode to the next, so a checkpoint is read and checked once per worker, not once
  per episode.
* **Checkpoints travel by value**: each actor fetches the bytes from the object store
  when it builds its planner, checks them against the run's ``denoiser_sha256`` /
  ``dqn_sha256`` and loads them from a private temporary file, so the nodes need no
  shared folder and can never play a different model than the one the run recorded.
* **Killed workers**: an episode is a pure function of ``(config, seed, episode)``, and
  only a whole episode ever comes back. An actor whose process dies is restarted
  (``MAX_RESTARTS``), rebuilds its planner and replays the episode it had from its first
  placement (``max_task_retries``); nothing of the lost attempt reached the registry.
  When the restarts are spent the run fails with ``WorkerDied`` and can be resumed.
* **Lost nodes**: each actor is pinned to the node it was placed on (spread over the
  nodes in turn), so an actor whose node leaves the cluster fails for good instead of
  waiting, possibly forever, for a CPU elsewhere. Its episode goes back to the queue
  and the workers that are left play it; a worker that cannot be reached for a while
  (a node going down, before the cluster knows) gets its episode taken away the same
  way and is pinged until it answers or is known lost. A lost worker is replaced by a
  new one on a node that is left and has a free slot (never the node it was lost on;
  at most ``MAX_RESTARTS`` times per worker). With no worker left the run fails with
  ``WorkerDied`` (resumable).
* **Ctrl-C / SIGTERM**: the outstanding episodes are cancelled and the actors killed,
  then the ``KeyboardInterrupt`` goes on to the run lifecycle (status ``interrupted``).
* **Connecting** happens before the run row is written (``connect``): a missing extra,
  an unreachable cluster or a cluster without room for one worker is one ``UserError``.
  The address is resolved as ``ray.init`` would (``--address``, ``$RAY_ADDRESS``, the
  address file of a local ``ray start``) and tried with one TCP connection first, since
  ``ray.init`` retries an address nothing listens on for minutes.

Ray is imported only here, and only for ``--backend ray``.
"""

from __future__ import annotations

import contextlib
import hashlib
import logging
import os
import socket
import tempfile
from collections import deque
from pathlib import Path
from typing import Any

from ...errors import UserError
from ...runs.progress import EvalProgress
from ...runs.registry import Registry
from ..config import EvalConfig, build_planner, checkpoint_path, needs, warn
from ..episode import EpisodeWriter, WorkerDied, play_episode

MAX_RESTARTS = 3
"""How often one worker is restarted after its process died (each restart replays, from
its start, the episode the dead process was playing)."""
CONNECT_TIMEOUT_S = 5.0
"""How long ``connect`` waits for a TCP connection to the cluster before refusing it."""
PROBES = 12
"""How often in a row a worker that cannot be reached is asked again (Ray waits a few
seconds for each answer) before it counts as lost."""
WAIT_S = 0.5
"""``ray.wait`` poll interval: the driver returns to Python this often to see Ctrl-C."""
DEFAULT_PORTS = {"ray://": 10001, "": 6379}
"""Ports Ray listens on when an address names none (Ray Client, the GCS)."""


class CheckpointTransferError(UserError):
    """Checkpoint bytes that arrived on a worker do not have the run's sha256."""


def import_ray():
    """The ``ray`` module, or a one-line ``UserError`` saying how to install it."""
    try:
        import ray
    except ImportError:
        raise UserError("--backend ray needs Ray, an optional extra: pip install -e '.[ray]' "
                        "(ray==2.60.0)") from None
    return ray


def _one_line(exc: BaseException) -> str:
    text = " ".join(str(exc).split())
    return text[:300] or type(exc).__name__


def _host_port(address: str) -> tuple[str, int] | None:
    """(host, port) that ``address`` (``host[:port]`` or ``ray://host[:port]``) names."""
    scheme = "ray://" if address.startswith("ray://") else ""
    rest = address[len(scheme):].rstrip("/")
    host, sep, port = rest.rpartition(":")
    if not sep:
        host, port = rest, str(DEFAULT_PORTS[scheme])
    host = host.strip("[]")  # [::1]:6379
    if not host or not port.isdigit():
        return None
    return host, int(port)


def _ray_lookup(address: str | None) -> tuple[str | None, str | None]:
    """Ray's own search for a cluster on this machine (``ray.init(address=None or
    "auto")`` runs it): the address it finds (None: none) and the address file that
    ``ray start`` writes. Raises ``LookupError`` where Ray 2.60's private helpers are
    missing (another Ray)."""
    try:
        from ray._common.utils import get_ray_address_file
        from ray._private import services
    except ImportError as exc:
        raise LookupError(str(exc)) from None
    path = get_ray_address_file(None)
    try:
        found = services.get_ray_address_from_environment(address, None)
    except ConnectionError:  # "auto" and nothing running
        found = None
    return found, path


def _resolve_address(address: str | None) -> tuple[str | None, str]:
    """The address ``ray.init(address=address)`` would join, and where it comes from (for
    the error message); None when it would start a new Ray instance on this machine.

    The order is Ray's: ``--address`` (a concrete one), else ``$RAY_ADDRESS``, else, for
    ``auto`` or no address, the cluster ``ray start`` recorded in its address file
    (``auto`` also takes a Ray process found running here). Raises ``UserError`` for
    ``auto`` when there is no cluster to join, and ``LookupError`` when Ray's search is
    not available (then ``ray.init`` is left to decide).
    """
    if address is not None and address != "auto":
        return address, "--address"
    env = os.environ.get("RAY_ADDRESS", "")
    if env and env != "auto":  # ray.init: $RAY_ADDRESS overrides None and "auto"
        return (None, "") if env == "local" else (env, "the RAY_ADDRESS environment variable")
    mode = "auto" if "auto" in (address, env) else None
    found, path = _ray_lookup(mode)
    if found is None:
        if mode == "auto":
            name = "--address auto" if address == "auto" else "RAY_ADDRESS=auto"
            raise UserError(f"{name}: no running Ray cluster found on this machine (no Ray "
                            f"process, none recorded in {path}); start one with "
                            "`ray start --head`, or give its host:port")
        return None, ""
    recorded = None
    with contextlib.suppress(OSError):
        recorded = Path(path).read_text().strip()
    if found == recorded:
        return found, f"{path} (the cluster `ray start` began on this machine)"
    return found, "a Ray process running on this machine"


def _check_reachable(address: str | None) -> None:
    """Refuse, in one line and within ``CONNECT_TIMEOUT_S``, a cluster address nothing
    listens on, wherever it came from (``--address``, ``$RAY_ADDRESS``, ``auto``, the
    address file of a local cluster): ``ray.init`` itself would retry it for minutes.
    No address (a new local instance) passes."""
    try:
        target, source = _resolve_address(address)
    except LookupError:  # not Ray 2.60: only a concrete --address can be checked here
        if address is None or address == "auto":
            return
        target, source = address, "--address"
    if target is None:
        return
    hp = _host_port(target)
    if hp is None:
        name = "--address" if source == "--address" else "RAY_ADDRESS"
        raise UserError(f"{name} {target!r} is not a Ray address (host:port, "
                        "ray://host:port or auto)")
    try:
        with socket.create_connection(hp, timeout=CONNECT_TIMEOUT_S):
            pass
    except OSError as exc:
        why = exc.strerror or type(exc).__name__
        if source == "--address":
            fix = "start it with `ray start --head` or check --address"
        elif source.startswith("the RAY_ADDRESS"):
            fix = "start it with `ray start --head`, or correct or unset RAY_ADDRESS"
        elif source.startswith("a Ray process"):
            fix = "stop it with `ray stop`, or give --address"
        else:  # the address file outlived its cluster
            fix = ("that cluster has stopped: start it again with `ray start --head`, or "
                   "clear the record with `ray stop`")
        where = "" if source == "--address" else f", from {source}"
        raise UserError(f"cannot reach the Ray cluster at {target}{where} ({why}); "
                        f"{fix}") from None


def connect(cfg: EvalConfig) -> int:
    """Connect this process to Ray (once); return how many workers the cluster can hold.

    ``cfg.address`` None does what ``ray.init()`` does: join ``$RAY_ADDRESS``, else the
    cluster ``ray start`` began on this machine, else start a Ray instance here (no
    dashboard). A process already connected keeps its connection. Raises ``UserError``
    (one line) when Ray is not installed, the address cannot be reached, or no node has
    ``cfg.threads`` CPUs.
    """
    ray = import_ray()
    _cluster_messages_to_stderr()
    if not (ray.is_initialized() and cfg.address in (None, "auto")):
        _check_reachable(cfg.address)  # every source of the address, before ray.init
    if ray.is_initialized():
        _check_same_cluster(ray, cfg.address)
    else:
        options: dict[str, Any] = {"logging_level": logging.WARNING, "log_to_driver": False}
        if cfg.address is None:
            options["include_dashboard"] = False
        try:
            ray.init(address=cfg.address, **options)
        except Exception as exc:
            where = f"at {cfg.address}" if cfg.address else "on this machine"
            hint = ""
            if cfg.address and os.environ.get("RAY_AUTH_MODE", "").lower() != "token":
                hint = (" (a cluster with token authentication also needs RAY_AUTH_MODE=token "
                        "and its token here: see docs/cluster.md)")
            raise UserError(f"cannot start or join a Ray cluster {where}: "
                            f"{_one_line(exc)}{hint}") from None
    fit = _worker_slots(ray, cfg.threads)
    if fit == 0:
        raise UserError(f"no node of the Ray cluster has the {cfg.threads} CPUs one worker "
                        f"needs (--threads {cfg.threads})")
    return fit


def _cluster_messages_to_stderr() -> None:
    """Ray's driver prints the cluster's messages (a worker died, a task is retried) on
    stdout, where ``eval`` writes its result: send them to stderr. This patches Ray
    2.60's private printer; where it is missing (another Ray), nothing changes."""
    with contextlib.suppress(Exception):
        from ray._private import worker as ray_worker

        original = ray_worker.print_to_stdstream
        if getattr(original, "to_stderr", False):
            return

        def print_to_stderr(data: dict, ignore_prefix: bool) -> None:
            original({**data, "is_err": True}, ignore_prefix)

        print_to_stderr.to_stderr = True  # type: ignore[attr-defined]
        ray_worker.print_to_stdstream = print_to_stderr


def _check_same_cluster(ray, address: str | None) -> None:
    """A process joins one cluster: refuse an ``--address`` other than the one it is on."""
    if address is None or address == "auto" or address.startswith("ray://"):
        return
    current = ray.get_runtime_context().gcs_address
    mine, theirs = _host_port(address), _host_port(current or "")
    if mine is not None and theirs is not None and mine[1] != theirs[1]:
        raise UserError(f"this process is already connected to the Ray cluster at {current}; "
                        f"it cannot also join {address}")


def _node_slots(ray, threads: int) -> dict[str, int]:
    """Workers of ``threads`` CPUs each that every live node holds, by node id."""
    return {n["NodeID"]: int(n.get("Resources", {}).get("CPU", 0)) // max(1, threads)
            for n in ray.nodes() if n.get("Alive")}


def _worker_slots(ray, threads: int) -> int:
    """Workers of ``threads`` CPUs each that the cluster's live nodes hold together."""
    return sum(_node_slots(ray, threads).values())


def _place(slots: dict[str, int], workers: int) -> list[str]:
    """The node of each of ``workers`` workers: spread over the nodes in turn (a lost
    node takes as few workers as it can), never more on a node than it holds."""
    free, nodes = dict(slots), []
    while len(nodes) < workers and any(free.values()):
        for node, n in free.items():
            if n > 0 and len(nodes) < workers:
                nodes.append(node)
                free[node] = n - 1
    return nodes


def resolve_ray_workers(cfg: EvalConfig, slots: int, episodes: int) -> int:
    """``--workers`` on Ray: 0 means every slot; more than the slots is capped (a worker
    that cannot be placed would wait forever), with a warning."""
    workers = slots if cfg.workers == 0 else cfg.workers
    if workers > slots:
        warn(f"--workers {workers} x --threads {cfg.threads} is more than the Ray cluster's "
             f"CPUs hold; using {slots} workers")
        workers = slots
    return max(1, min(workers, episodes))


# ---------------------------------------------------------------------------- workers
class EpisodeWorker:
    """A Ray actor's body: one planner, built on first use, that plays episodes.

    ``play`` returns the episode's ``episodes`` row and ``decisions`` rows (no run_id),
    exactly as ``episode.play_episode`` does in a local process.
    """

    def __init__(self, cfg_dict: dict[str, Any], threads: int):
        import torch

        torch.set_num_threads(max(1, threads))  # Ray sets OMP_NUM_THREADS to num_cpus
        self.cfg = EvalConfig.from_dict(cfg_dict)
        self.planner = None

    def ping(self) -> bool:
        """Answers once the actor is reachable again (after ``ActorUnavailableError``)."""
        return True

    def play(self, episode: int, blobs: dict[str, list]) -> tuple[dict, list[dict]]:
        """Play one episode; ``blobs`` maps ``denoiser``/``dqn`` to ``[ObjectRef]`` of the
        checkpoint's bytes (wrapped in a list, so Ray fetches them only when needed)."""
        if self.planner is None:
            self.planner = self._build(blobs)
        return play_episode(self.planner, self.cfg, episode)

    def _build(self, blobs: dict[str, list]):
        import ray

        cfg = EvalConfig.from_dict(self.cfg.to_dict())
        with tempfile.TemporaryDirectory(prefix="difftetris-ckpt-",
                                         ignore_cleanup_errors=True) as tmp:
            for kind, (ref,) in blobs.items():
                data = ray.get(ref)
                expected = getattr(cfg, f"{kind}_sha256")
                got = hashlib.sha256(data).hexdigest()
                if got != expected:
                    raise CheckpointTransferError(
                        f"the {kind} checkpoint arrived on a Ray worker with sha256 "
                        f"{got[:12]}, not the run's {str(expected)[:12]}; refusing to play")
                path = Path(tmp) / f"{kind}.safetensors"
                path.write_bytes(data)
                setattr(cfg, kind, str(path))
            return build_planner(cfg)  # the weights are in memory once this returns


def put_checkpoints(ray, cfg: EvalConfig) -> dict[str, list]:
    """The run's checkpoints, read here, checked by sha256 and put in the object store."""
    blobs: dict[str, list] = {}
    for kind, needed in zip(("denoiser", "dqn"), needs(cfg), strict=True):
        if not needed:
            continue
        path = checkpoint_path(getattr(cfg, kind), kind)
        data = Path(path).read_bytes()
        digest = hashlib.sha256(data).hexdigest()
        if digest != getattr(cfg, f"{kind}_sha256"):
            raise CheckpointTransferError(f"{kind} checkpoint {path} changed after the run "
                                          f"started (sha256 {digest[:12]}); refusing to play")
        blobs[kind] = [ray.put(data)]
    return blobs


class _Lost(Exception):
    """An episode that did not come back because its worker was lost, or could not be
    reached, through no fault of the episode: it is played again by a worker that is
    left. ``gone``: the worker cannot come back (its node left the cluster)."""

    def __init__(self, why: str, gone: bool):
        super().__init__(why)
        self.gone = gone


def _result(ray, ref, node_alive) -> tuple[dict, list[dict]]:
    """The episode a finished task returned; a worker's own error as itself; a dead
    worker on a live node (restarts spent) as ``WorkerDied``; a worker that its node took
    with it, or that cannot be reached for now, as ``_Lost``. ``node_alive()`` tells
    whether the worker's node is still in the cluster."""
    from ray import exceptions as rex

    try:
        return ray.get(ref)
    except rex.ActorUnschedulableError:  # its restart is pinned to a node that is gone
        raise _Lost("its node left the cluster", gone=True) from None
    except rex.ActorUnavailableError:  # unreachable: restarting, or its node is failing
        raise _Lost("it could not be reached", gone=False) from None
    except rex.RayActorError as exc:
        if exc.actor_init_failed:
            raise UserError(f"a Ray worker could not start ({_one_line(exc)}); is "
                            "difftetris-cli installed on every node? (docs/cluster.md)") from None
        if not node_alive():
            raise _Lost("its node left the cluster", gone=True) from None
        raise WorkerDied(f"a Ray worker died {MAX_RESTARTS + 1} times (killed or out of "
                         "memory)") from None
    except (rex.WorkerCrashedError, rex.ObjectLostError, rex.NodeDiedError):
        if not node_alive():
            raise _Lost("its node left the cluster", gone=True) from None
        raise WorkerDied("a Ray worker or its node was lost") from None
    except rex.RayTaskError as exc:  # the episode itself raised: raise that, not Ray's wrap
        if isinstance(exc.cause, Exception):
            raise exc.cause from None
        raise


def _stop(ray, running: dict, actors: list) -> None:
    """Cancel what is queued, then end the actors (a running actor task is not
    interruptible); their episodes were never written and are replayed by a resume."""
    for ref in running:
        with contextlib.suppress(Exception):
            ray.cancel(ref)
    for actor in actors:
        if actor is not None:
            with contextlib.suppress(Exception):
                ray.kill(actor, no_restart=True)


def run_episodes_ray(cfg: EvalConfig, registry: Registry, run_id: str, todo: list[int],
                     progress: EvalProgress | None = None) -> int:
    """Play ``todo`` on Ray and write each episode as it finishes. Returns decisions.

    Each worker is pinned to a node (hard node affinity): a worker whose process dies is
    restarted on its node by Ray, while a worker whose node leaves the cluster fails
    at once instead of waiting for a CPU elsewhere, and its episode goes back to the
    queue for the workers that are left. A worker that cannot be reached for a moment
    gets its episode taken away and is asked (``ping``) until it answers or is known
    lost (at most ``PROBES`` times). A lost worker is replaced on a node that is left
    where a slot is free. The run fails with ``WorkerDied`` when no worker is left.
    """
    if not todo:
        return 0
    ray = import_ray()
    from ray.util.scheduling_strategies import NodeAffinitySchedulingStrategy

    slots = connect(cfg)
    workers = resolve_ray_workers(cfg, slots, len(todo))
    nodes = _place(_node_slots(ray, cfg.threads), workers)
    blobs = put_checkpoints(ray, cfg)
    actor_cls = ray.remote(EpisodeWorker)
    options = {"num_cpus": cfg.threads, "max_restarts": MAX_RESTARTS,
               "max_task_retries": MAX_RESTARTS}
    cfg_dict = cfg.to_dict()
    writer = EpisodeWriter(registry, run_id, None)  # workers hand over whole episodes
    queue = deque(todo)
    actors: list = []  # by worker; None once the worker is lost
    running: dict = {}  # ObjectRef -> (worker, its episode, or None for a ping)
    idle: list[int] = []  # workers with nothing to do (the queue was empty)
    probes = [0] * len(nodes)  # unanswered pings of each worker in a row
    replaced = [0] * len(nodes)  # new workers started in each worker's place
    lost_on: set[str] = set()  # nodes a worker was lost on: no new worker goes there
    total = 0

    def submit(worker: int) -> None:
        episode = queue.popleft()
        running[actors[worker].play.remote(episode, blobs)] = (worker, episode)

    def node_alive(worker: int) -> bool:
        return any(n["NodeID"] == nodes[worker] and n.get("Alive") for n in ray.nodes())

    def start(node: str):
        return actor_cls.options(**options, scheduling_strategy=NodeAffinitySchedulingStrategy(
            node, soft=False)).remote(cfg_dict, cfg.threads)

    def free_node() -> str | None:
        """A live node, not one a worker was lost on, with a slot no live worker holds
        (the one with the most such slots)."""
        free = {node: n - sum(a is not None and nodes[w] == node
                              for w, a in enumerate(actors))
                for node, n in _node_slots(ray, cfg.threads).items() if node not in lost_on}
        best = max(free, key=free.get, default=None)
        return best if best is not None and free[best] > 0 else None

    def lose(worker: int, why: str) -> None:
        with contextlib.suppress(Exception):
            ray.kill(actors[worker], no_restart=True)
        actors[worker] = None
        lost_on.add(nodes[worker])
        node = free_node() if replaced[worker] < MAX_RESTARTS else None
        if node is not None:  # a new worker in its place, on a node that is left
            replaced[worker] += 1
            nodes[worker], probes[worker] = node, 0
            actors[worker] = start(node)
            idle.append(worker)
            warn(f"a Ray worker was lost ({why}); a new one starts on node {node[:12]}")
            return
        left = sum(a is not None for a in actors)
        if left:  # (none left: the run fails with one line)
            warn(f"a Ray worker was lost ({why}); {left} of {len(nodes)} workers go on")

    try:
        actors = [start(node) for node in nodes]
        idle = list(range(len(actors)))
        while queue or any(ep is not None for _, ep in running.values()):
            while queue and idle:
                submit(idle.pop())
            if not running:
                raise WorkerDied(f"every Ray worker was lost ({len(nodes)} started)")
            done, _ = ray.wait(list(running), num_returns=1, timeout=WAIT_S)
            for ref in done:
                worker, episode = running.pop(ref)
                try:
                    out = _result(ray, ref, lambda w=worker: node_alive(w))
                except _Lost as exc:
                    if episode is not None:  # nothing of it was written: play it again
                        queue.appendleft(episode)
                        warn(f"episode {episode} did not come back from its Ray worker "
                             f"({exc}); it starts again on the next free worker")
                    probes[worker] += 1
                    if exc.gone or probes[worker] > PROBES:
                        lose(worker, str(exc))
                    else:  # ask again; its episode goes to whoever is free first
                        running[actors[worker].ping.remote()] = (worker, None)
                    continue
                probes[worker] = 0
                if queue:  # keep the worker busy while this process writes
                    submit(worker)
                else:
                    idle.append(worker)
                if episode is None:  # a ping answered: the worker is back
                    continue
                row, decisions = out
                row = writer.finish(row, decisions)
                total += len(decisions)
                if progress is not None:
                    progress.episode_done(row, len(decisions), parallel=True)
    except BaseException:  # Ctrl-C, SIGTERM, a failed episode: stop the rest
        _stop(ray, running, actors)
        raise
    _stop(ray, running, actors)  # pings still out; free the CPUs for the next run
    return total
