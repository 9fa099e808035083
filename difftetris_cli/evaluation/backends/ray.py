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
* **Ctrl-C / SIGTERM**: the outstanding episodes are cancelled and the actors killed,
  then the ``KeyboardInterrupt`` goes on to the run lifecycle (status ``interrupted``).
* **Connecting** happens before the run row is written (``connect``): a missing extra,
  an unreachable ``--address`` or a cluster without room for one worker is one
  ``UserError``.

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
"""How long ``connect`` waits for a TCP connection to ``--address`` before refusing it."""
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


def _check_reachable(address: str) -> None:
    """Refuse, in one line and within ``CONNECT_TIMEOUT_S``, an address nothing listens on.

    (``ray.init`` itself would retry an unreachable address for minutes.)
    """
    target = address
    if address == "auto":
        with contextlib.suppress(Exception):  # Ray's own lookup: $RAY_ADDRESS, /tmp/ray
            from ray._private import services

            target = services.canonicalize_bootstrap_address(address) or ""
        if not target:
            raise UserError("--address auto: no running Ray cluster found on this machine "
                            "(start one with `ray start --head`, or give its host:port)")
        if target == "auto":  # Ray's lookup is unavailable: let ray.init find it
            return
    hp = _host_port(target)
    if hp is None:
        raise UserError(f"--address {address!r} is not a Ray address (host:port, "
                        "ray://host:port or auto)")
    try:
        with socket.create_connection(hp, timeout=CONNECT_TIMEOUT_S):
            pass
    except OSError as exc:
        why = exc.strerror or type(exc).__name__
        raise UserError(f"cannot reach the Ray cluster at {address} ({why}); start it with "
                        "`ray start --head` or check --address") from None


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
    if cfg.address is not None:
        _check_reachable(cfg.address)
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


def _worker_slots(ray, threads: int) -> int:
    """Workers of ``threads`` CPUs each that the cluster's live nodes hold together."""
    nodes = [n for n in ray.nodes() if n.get("Alive")]
    return sum(int(n.get("Resources", {}).get("CPU", 0)) // max(1, threads) for n in nodes)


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


def _result(ray, ref) -> tuple[dict, list[dict]]:
    """The episode a finished task returned; a worker's own error as itself, a dead
    worker (restarts spent) as ``WorkerDied``."""
    from ray import exceptions as rex

    try:
        return ray.get(ref)
    except rex.RayActorError as exc:
        if exc.actor_init_failed:
            raise UserError(f"a Ray worker could not start ({_one_line(exc)}); is "
                            "difftetris-cli installed on every node? (docs/cluster.md)") from None
        raise WorkerDied(f"a Ray worker died {MAX_RESTARTS + 1} times (killed, out of memory, "
                         "or its node was lost)") from None
    except (rex.WorkerCrashedError, rex.ObjectLostError, rex.NodeDiedError):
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
        with contextlib.suppress(Exception):
            ray.kill(actor, no_restart=True)


def run_episodes_ray(cfg: EvalConfig, registry: Registry, run_id: str, todo: list[int],
                     progress: EvalProgress | None = None) -> int:
    """Play ``todo`` on Ray and write each episode as it finishes. Returns decisions."""
    if not todo:
        return 0
    ray = import_ray()
    slots = connect(cfg)
    workers = resolve_ray_workers(cfg, slots, len(todo))
    blobs = put_checkpoints(ray, cfg)
    actor_cls = ray.remote(EpisodeWorker).options(
        num_cpus=cfg.threads, max_restarts=MAX_RESTARTS, max_task_retries=MAX_RESTARTS)
    cfg_dict = cfg.to_dict()
    writer = EpisodeWriter(registry, run_id, None)  # workers hand over whole episodes
    queue = deque(todo)
    actors: list = []
    running: dict = {}  # ObjectRef -> the actor playing it
    total = 0

    def submit(actor) -> None:
        running[actor.play.remote(queue.popleft(), blobs)] = actor

    try:
        actors = [actor_cls.remote(cfg_dict, cfg.threads) for _ in range(workers)]
        for actor in actors:
            submit(actor)
        while running:
            done, _ = ray.wait(list(running), num_returns=1, timeout=WAIT_S)
            for ref in done:
                actor = running.pop(ref)
                row, decisions = _result(ray, ref)
                if queue:  # keep the worker busy while this process writes
                    submit(actor)
                row = writer.finish(row, decisions)
                total += len(decisions)
                if progress is not None:
                    progress.episode_done(row, len(decisions), parallel=True)
    except BaseException:  # Ctrl-C, SIGTERM, a failed episode: stop the rest
        _stop(ray, running, actors)
        raise
    _stop(ray, {}, actors)  # free their CPUs for the next run
    return total
