"""Stage timers: the planner's own hooks for ``bench``'s breakdown of a decision.

A planner calls ``timer.stage(name)`` around each stage of a decision (forward passes,
feasibility masks, simulation, scoring) and ``timer.detail(name)`` around finer parts.
The default, ``NO_TIMER``, hands out one shared do-nothing context (a fraction of a
microsecond per stage); ``StageTimer`` records wall time. Stages are exclusive: a stage
entered inside another counts for the outer one (the critic's own feasibility mask is
scoring, not masks). Details are inclusive and kept apart from the stages.
"""

from __future__ import annotations

import time


class _Null:
    __slots__ = ()

    def __enter__(self) -> None:
        return None

    def __exit__(self, *exc) -> None:
        return None


_NULL = _Null()


class NullTimer:
    """Times nothing (the planner's default)."""

    def stage(self, name: str) -> _Null:
        return _NULL

    def detail(self, name: str) -> _Null:
        return _NULL


NO_TIMER = NullTimer()


class _Span:
    __slots__ = ("owner", "name", "inclusive", "t0", "counted")

    def __init__(self, owner: StageTimer, name: str, inclusive: bool):
        self.owner, self.name, self.inclusive = owner, name, inclusive

    def __enter__(self) -> None:
        owner = self.owner
        self.counted = self.inclusive or owner.depth == 0
        if not self.inclusive:
            owner.depth += 1
        self.t0 = time.perf_counter()

    def __exit__(self, *exc) -> None:
        dt = time.perf_counter() - self.t0
        owner = self.owner
        if not self.inclusive:
            owner.depth -= 1
        if self.counted:
            table = owner.details if self.inclusive else owner.stages
            table[self.name] = table.get(self.name, 0.0) + dt


class StageTimer:
    """Seconds per stage (exclusive) and per detail (inclusive) over the calls it saw."""

    def __init__(self) -> None:
        self.stages: dict[str, float] = {}
        self.details: dict[str, float] = {}
        self.depth = 0

    def stage(self, name: str) -> _Span:
        return _Span(self, name, inclusive=False)

    def detail(self, name: str) -> _Span:
        return _Span(self, name, inclusive=True)
