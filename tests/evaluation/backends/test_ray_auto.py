"""``RAY_ADDRESS=auto`` (``ray.init``'s own spelling for "find the cluster on this
machine"): not a host name, and never a reason to skip the probe. Ray's search for a local
cluster (``_ray_lookup``) is replaced by one that records what it was asked and answers
what each test needs, so no Ray process on this machine decides the outcome, and
``ray.init`` fails the test if it is reached: the probe must refuse first."""

from __future__ import annotations

import socket
from pathlib import Path

import pytest

from difftetris_cli.errors import UserError
from difftetris_cli.evaluation.config import EvalConfig

ray = pytest.importorskip("ray")

from difftetris_cli.evaluation.backends import ray as RB  # noqa: E402  (after the skip)


def closed_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


@pytest.fixture
def lookup(monkeypatch, tmp_path):
    """Ray's local search, replaced: ``lookup.found`` is what it finds, ``lookup.asked``
    the modes it was asked for; the address file ``ray start`` writes lies in tmp_path."""
    file = tmp_path / "ray_current_cluster"

    class Lookup:
        def __init__(self):
            self.found: str | None = None
            self.asked: list[str | None] = []
            self.path = str(file)

        def __call__(self, mode):
            self.asked.append(mode)
            if self.found is not None and mode == "auto":
                return self.found, self.path
            return None, self.path

    fake = Lookup()
    monkeypatch.setattr(RB, "_ray_lookup", fake)
    monkeypatch.setenv("RAY_ADDRESS", "auto")
    return fake


@pytest.fixture
def no_init(monkeypatch):
    """``ray`` as a process that has not joined a cluster, whose ``ray.init`` must not run."""
    def init(*args, **kwargs):
        raise AssertionError("ray.init was reached: the probe did not refuse first")

    monkeypatch.setattr(ray, "is_initialized", lambda: False)
    monkeypatch.setattr(ray, "init", init)


@pytest.mark.parametrize("address", [None, "auto"])
def test_ray_address_auto_with_nothing_running_is_refused_in_one_line(lookup, no_init, address):
    with pytest.raises(UserError) as err:
        RB.connect(EvalConfig(backend="ray", address=address))
    message = str(err.value)
    name = "--address auto" if address == "auto" else "RAY_ADDRESS=auto"
    assert message.startswith(f"{name}: no running Ray cluster found"), message
    assert "ray start --head" in message and "\n" not in message
    assert lookup.asked == ["auto"]  # Ray's search for "auto", not a host called auto


@pytest.mark.parametrize("address", [None, "auto"])
def test_ray_address_auto_probes_the_cluster_it_finds(lookup, no_init, address):
    """Ray's search finds the address ``ray start`` recorded, but nothing listens there
    any more: refused, naming the address and where it came from, before ``ray.init``."""
    found = f"127.0.0.1:{closed_port()}"
    lookup.found = found
    Path(lookup.path).write_text(found + "\n")  # recorded by `ray start`
    with pytest.raises(UserError) as err:
        RB.connect(EvalConfig(backend="ray", address=address))
    message = str(err.value)
    assert message.startswith(f"cannot reach the Ray cluster at {found}"), message
    assert lookup.path in message and "ray stop" in message
    assert "auto" not in message.split(",")[0]  # the cluster's address, not "auto"
    assert lookup.asked == ["auto"]


def test_ray_address_auto_resolves_to_a_listening_cluster(lookup):
    """Something listens at the address found: it is the address ``ray.init`` would join,
    and the probe lets it through."""
    with socket.socket() as server:
        server.bind(("127.0.0.1", 0))
        server.listen()
        found = f"127.0.0.1:{server.getsockname()[1]}"
        lookup.found = found
        target, source = RB._resolve_address(None)
        assert target == found and "Ray process" in source
        RB._check_reachable(None)  # no error
        RB._check_reachable("auto")
    assert lookup.asked == ["auto", "auto", "auto"]


def test_a_concrete_ray_address_is_still_taken_as_given(monkeypatch):
    """Beside ``auto``: a host:port in ``RAY_ADDRESS`` is the address, and ``local`` starts
    a new instance (no probe, no search)."""
    def no_search(mode):
        raise AssertionError("Ray's search ran for a concrete RAY_ADDRESS")

    monkeypatch.setattr(RB, "_ray_lookup", no_search)
    monkeypatch.setenv("RAY_ADDRESS", "10.0.0.7:6379")
    assert RB._resolve_address(None) == ("10.0.0.7:6379", "the RAY_ADDRESS environment variable")
    assert RB._resolve_address("auto")[0] == "10.0.0.7:6379"
    monkeypatch.setenv("RAY_ADDRESS", "local")
    assert RB._resolve_address(None) == (None, "")
