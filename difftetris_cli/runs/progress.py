"""Rich progress bars on stderr (results go to stdout)."""

from __future__ import annotations

import time

from rich.console import Console
from rich.progress import (
    BarColumn,
    MofNCompleteColumn,
    Progress,
    TextColumn,
    TimeElapsedColumn,
    TimeRemainingColumn,
)

stderr_console = Console(stderr=True)


def make_progress(transient: bool = False) -> Progress:
    return Progress(
        TextColumn("[bold]{task.description}"),
        BarColumn(),
        MofNCompleteColumn(),
        TextColumn("{task.fields[info]}"),
        TimeElapsedColumn(),
        TextColumn("ETA"),
        TimeRemainingColumn(),
        console=stderr_console,
        transient=transient,
    )


class EvalProgress:
    """Episodes done, decisions/s and ETA for an evaluation."""

    def __init__(self, progress: Progress, total_episodes: int, max_steps: int,
                 description: str = "eval"):
        self.progress = progress
        self.max_steps = max_steps
        self.task = progress.add_task(description, total=total_episodes, info="")
        self.start = time.perf_counter()
        self.decisions = 0
        self.scores: list[int] = []
        self._in_episode = 0

    def _info(self) -> str:
        rate = self.decisions / max(1e-9, time.perf_counter() - self.start)
        mean = sum(self.scores) / len(self.scores) if self.scores else 0.0
        return f"{rate:6.1f} dec/s  mean score {mean:.1f}"

    def decision(self) -> None:
        self.decisions += 1
        self._in_episode += 1
        if self.decisions % 25 == 0:
            frac = min(self._in_episode / max(1, self.max_steps), 0.99)
            done = len(self.scores)
            self.progress.update(self.task, completed=done + frac, info=self._info())

    def episode_done(self, row: dict, n_decisions: int, parallel: bool = False) -> None:
        if parallel:
            self.decisions += n_decisions
        self._in_episode = 0
        self.scores.append(int(row["score"]))
        self.progress.update(self.task, completed=len(self.scores), info=self._info())
