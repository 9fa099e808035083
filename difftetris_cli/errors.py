"""The one-line errors meant for the user, and the option checks every config shares.

``UserError`` is the base of every error whose message is for the person at the
keyboard; each layer raises its own subclass (``game.dataset.DatasetError``,
``planning.base.PlanningError``, ``planning.checkpoints.CheckpointError``), and only the
CLI turns one into ``Error: ...`` on stderr and exit code 2. ``OptionError`` names the
config field at fault; the CLI words it as the ``--flag``.
"""

from __future__ import annotations

import math
import sys
from collections.abc import Iterable
from typing import Any

INT64_MAX = 2**63 - 1
"""Largest integer SQLite (and numpy's int64) stores: the cap of every integer option."""


def one_line(exc: BaseException) -> str:
    """An exception as a warning's clause: its type and the first line of its text."""
    text = str(exc).strip().splitlines()
    return f"{type(exc).__name__}: {text[0][:160]}" if text else type(exc).__name__


def warn(message: str) -> None:
    """One ``Warning: ...`` line on stderr (a fallback the run goes on with)."""
    print(f"Warning: {message}", file=sys.stderr, flush=True)


class UserError(Exception):
    """Bad input or a bad file: a one-line message that says what to do next."""


class OptionError(UserError):
    """A config field with a bad value: ``field`` (the dataclass name) and ``problem``."""

    def __init__(self, field: str, problem: str):
        super().__init__(f"{field} {problem}")
        self.field, self.problem = field, problem

    def as_flag(self) -> str:
        """The message with the field written as its command-line flag."""
        return f"--{self.field.replace('_', '-')} {self.problem}"


def check_int(field: str, value: Any, lo: int = 1, hi: int = INT64_MAX) -> None:
    """``value`` is an int (not a bool) in ``[lo, hi]``."""
    if isinstance(value, bool) or not isinstance(value, int):
        raise OptionError(field, f"must be an integer (got {value!r})")
    if lo == 1 and value < 1:
        raise OptionError(field, f"must be a positive integer (got {value})")
    if not lo <= value <= hi:
        raise OptionError(field, f"must be between {lo} and {hi} (got {value})")


def check_float(field: str, value: Any, lo: float = -math.inf, hi: float = math.inf,
                lo_open: bool = False, hi_open: bool = False) -> None:
    """``value`` is a finite number in the interval ``lo .. hi`` (open ends as asked)."""
    if isinstance(value, bool) or not isinstance(value, int | float) or not math.isfinite(value):
        raise OptionError(field, f"must be a finite number (got {value!r})")
    below = value <= lo if lo_open else value < lo
    above = value >= hi if hi_open else value > hi
    if below or above:
        left, right = "(" if lo_open else "[", ")" if hi_open else "]"
        if hi == math.inf and lo_open and lo == 0:
            raise OptionError(field, f"must be > 0 (got {value})")
        if hi == math.inf:
            raise OptionError(field, f"must be {'>' if lo_open else '>='} {lo:g} (got {value})")
        raise OptionError(field, f"must be in {left}{lo:g}, {hi:g}{right} (got {value})")


def check_choice(field: str, value: Any, choices: Iterable[str]) -> None:
    choices = tuple(choices)
    if value not in choices:
        raise OptionError(field, f"must be one of {', '.join(choices)} (got {value!r})")
