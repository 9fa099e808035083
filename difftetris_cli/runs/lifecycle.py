"""The one run lifecycle every registering command goes through.

``running`` (set by ``Registry.start_run``) ends as ``complete`` when the block finishes,
``interrupted`` on Ctrl-C or SIGTERM, and ``failed`` (with the error) on any other
exception. SIGTERM is turned into ``Terminated`` (a ``KeyboardInterrupt``) in the main
thread for the block's duration, so a ``kill`` is recorded like a Ctrl-C. While the
final status is written, further SIGINT/SIGTERM are ignored, so a second signal cannot
leave the run ``running``. Used by ``eval``, ``gen-data``, ``train-denoiser`` and
``train-dqn``.

Given the call that registers the run instead of its id, the lifecycle begins before the
run exists: a Ctrl-C or SIGTERM while the call writes is held until it returns, then
raised inside the block, so no signal falls between the run's row and its lifecycle
(``eval`` registers, claims and opens its progress bars there).
"""

from __future__ import annotations

import contextlib
import signal
import threading
from collections.abc import Callable, Iterator

from .registry import Registry

MARKED_INTERRUPTED: list[tuple[str, str]] = []
"""``(run_id, registry path)`` of every run this process marked ``interrupted``, in order:
the CLI's Ctrl-C line names the run only when its command marked one."""


class Terminated(KeyboardInterrupt):
    """SIGTERM, raised in the main thread so the run is marked interrupted."""


def _raise_terminated(signum, frame):  # pragma: no cover - signal handler
    raise Terminated()


def signal_behind(exc: BaseException) -> KeyboardInterrupt | None:
    """The Ctrl-C or SIGTERM an exception was raised from, if any: a signal that lands
    inside C code which calls back into Python (numba loading a compiled kernel does) comes
    out as that code's own error (a ``SystemError``) with the ``KeyboardInterrupt`` as its
    cause or context."""
    seen: set[int] = set()
    stack: list[BaseException | None] = [exc]
    while stack:
        e = stack.pop()
        if e is None or id(e) in seen:
            continue
        seen.add(id(e))
        if isinstance(e, KeyboardInterrupt):
            return e
        stack += [e.__cause__, e.__context__]
    return None


@contextlib.contextmanager
def shielded() -> Iterator[None]:
    """Ignore SIGINT and SIGTERM inside (the main thread only; elsewhere a no-op)."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    previous = signal.signal(signal.SIGINT, signal.SIG_IGN)
    term = signal.signal(signal.SIGTERM, signal.SIG_IGN)
    try:
        yield
    finally:
        signal.signal(signal.SIGINT, previous)
        signal.signal(signal.SIGTERM, term)


@contextlib.contextmanager
def held() -> Iterator[None]:
    """Hold SIGINT and SIGTERM inside and raise the first one (``KeyboardInterrupt``,
    ``Terminated``) when the block ends (the main thread only; elsewhere a no-op)."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    got: list[int] = []

    def hold(signum, frame):  # pragma: no cover - signal handler
        got.append(signum)

    previous = signal.signal(signal.SIGINT, hold)
    term = signal.signal(signal.SIGTERM, hold)
    try:
        yield
    finally:
        signal.signal(signal.SIGINT, previous)
        signal.signal(signal.SIGTERM, term)
    if got:
        raise Terminated() if got[0] == signal.SIGTERM else KeyboardInterrupt()


@contextlib.contextmanager
def run_lifecycle(registry: Registry, run: str | Callable[[], str],
                  on_stop: Callable[[], None] | None = None) -> Iterator[str]:
    """Keep the run's status true around the block (see the module docstring); yields
    its id.

    ``run`` is the run's id, or the call that registers it and returns its id (signals
    held while it runs; if it raises, nothing was registered to mark). ``on_stop()`` runs
    (shielded, errors suppressed) before an ``interrupted`` or ``failed`` status is
    written: the eval runner drops unfinished episodes there. A ``KeyboardInterrupt``
    (Ctrl-C or SIGTERM) is re-raised as ``KeyboardInterrupt``.
    """
    main = threading.current_thread() is threading.main_thread()
    previous = signal.signal(signal.SIGTERM, _raise_terminated) if main else None
    run_id: str | None = None

    def close(status: str, error: str | None = None) -> None:
        with shielded():
            if on_stop is not None:
                with contextlib.suppress(Exception):
                    on_stop()
            registry.set_status(run_id, status, error=error)

    try:
        if callable(run):
            with held():
                run_id = run()
        else:
            run_id = run
        yield run_id
    except BaseException as exc:
        if run_id is None:  # stopped or failed before the run was registered
            raise
        if signal_behind(exc) is not None:  # Ctrl-C, SIGTERM, or one behind another error
            close("interrupted")
            MARKED_INTERRUPTED.append((run_id, str(registry.path)))
            raise KeyboardInterrupt from None
        close("failed", f"{type(exc).__name__}: {exc}")
        raise
    finally:
        if main:
            signal.signal(signal.SIGTERM, previous)
    registry.set_status(run_id, "complete")
