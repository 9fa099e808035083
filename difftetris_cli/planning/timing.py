"""Stage timers: the planner's own hooks for ``bench``'s breakdown of a decision.

A planner calls ``timer.stage(name)`` around each stage of a decision (forward passes,
feasibility masks, simulation, scoring) and ``timer.detail(name)`` around finer parts.
The default, ``NO_TIMER``, hands out one shared do-nothing context (a fraction of a
microsecond per stage); ``StageTimer`` records wall time. Stages are exclusive: a stage
entered inside another counts for the outer one (the critic's own feasibility mask is
scoring, not masks). Details are inclusive and kept apart from the stages.

``timer.part(name)`` is a stage that nests the other way: it keeps its own time only (its
self time): a part entered inside another part is taken out of the enclosing one.
The causal planner times its decision with parts (decode, engine, tail, scoring,
expectimax), so that they and the rest of the decision add up to its whole time.
``timer.count(name, n)`` adds ``n`` to a counter (the token rows the model ran, per
position: the bench's floor reads them).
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

    def part(self, name: str) -> _Null:
        return _NULL

    def count(self, name: str, n: int) -> None:
        return None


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
        self.t0 = owner.clock()

    def __exit__(self, *exc) -> None:
        owner = self.owner
        dt = owner.clock() - self.t0
        if not self.inclusive:
            owner.depth -= 1
        if self.counted:
            table = owner.details if self.inclusive else owner.stages
            table[self.name] = table.get(self.name, 0.0) + dt


class _Part:
    """A self-timed span: its own time, less that of the parts and stages inside it."""

    __slots__ = ("owner", "name", "t0", "inner")

    def __init__(self, owner: StageTimer, name: str):
        self.owner, self.name = owner, name

    def __enter__(self) -> None:
        self.inner = 0.0
        self.owner.open.append(self)
        self.t0 = self.owner.clock()

    def __exit__(self, *exc) -> None:
        owner = self.owner
        dt = owner.clock() - self.t0
        owner.open.pop()
        stages = owner.stages
        stages[self.name] = stages.get(self.name, 0.0) + dt - self.inner
        if owner.open:
            owner.open[-1].inner += dt


class StageTimer:
    """Seconds per stage (exclusive) and per detail (inclusive) over the calls it saw;
    parts (self time) and counters (``part``, ``count``)."""

    def __init__(self, clock=time.perf_counter) -> None:
        self.clock = clock
        """Seconds now: wall time (the default), or e.g. ``time.process_time`` (CPU time)."""
        self.stages: dict[str, float] = {}
        self.details: dict[str, float] = {}
        self.counts: dict[str, int] = {}
        self.depth = 0
        self.open: list[_Part] = []

    def stage(self, name: str) -> _Span:
        return _Span(self, name, inclusive=False)

    def detail(self, name: str) -> _Span:
        return _Span(self, name, inclusive=True)

    def part(self, name: str) -> _Part:
        return _Part(self, name)

    def count(self, name: str, n: int) -> None:
        self.counts[name] = self.counts.get(name, 0) + int(n)
