"""``show RUN --gif``: a recorded episode as an animated GIF, one frame per decision (the
board before it, the executed placement highlighted)."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from ...game import engine as T

GIF_FPS = 4.0
"""Frames per second of ``show --gif``."""
GIF_MAX_FRAMES = 300
"""Decisions ``show --gif`` animates at most (a 2000-step episode would be a huge file)."""


def episode_gif(decisions: Sequence[dict[str, Any]], path: str | Path, fps: float = GIF_FPS,
                title: str = "", start_score: int = 0) -> int:
    """Animate recorded decisions (``decisions`` rows, step order) as a GIF at ``path``.

    Each frame is the board before the decision with the executed placement
    highlighted (simulated with the engine); ``start_score`` is the score before the
    first one. Returns the number of frames.
    """
    from matplotlib.animation import PillowWriter
    from matplotlib.colors import ListedColormap

    cmap = ListedColormap(["#f4f4f4", "#6b6b6b", "#f2b705", "#d62728"])  # empty/filled/new/bad
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(2.6, 4.6), dpi=80)
    FigureCanvasAgg(fig)
    ax = fig.add_axes((0.05, 0.02, 0.9, 0.82))
    image = ax.imshow(np.zeros((T.ROWS, T.COLS)), cmap=cmap, vmin=0, vmax=3,
                      interpolation="nearest")
    ax.set_xticks(np.arange(-0.5, T.COLS), minor=True)
    ax.set_yticks(np.arange(-0.5, T.ROWS), minor=True)
    ax.grid(which="minor", color="white", lw=0.5)
    ax.tick_params(which="both", length=0, labelbottom=False, labelleft=False)
    caption = fig.text(0.5, 0.985, "", ha="center", va="top", fontsize=7)
    writer = PillowWriter(fps=fps)
    score = start_score
    with writer.saving(fig, str(path), dpi=80):
        for d in decisions:
            board = T.unpack_board_bytes(d["board"])
            piece, action = int(d["piece"]), int(d["action"])
            sim = T.placement(board, piece, action)
            frame = board.astype(np.int64)
            if sim["feasible"]:
                frame[sim["cells"]] = 2
            else:
                frame[0, :] = np.where(frame[0, :] == 1, 1, 3)
            image.set_data(frame)
            what = T.action_text(action) if sim["feasible"] else "infeasible"
            caption.set_text(f"{title}\nep {d['episode']} step {d['step']}  score {score}\n"
                             f"{T.PIECE_NAMES[piece]} -> {what}  next "
                             f"{T.PIECE_NAMES[int(d['next_piece'])]}  regret {d['regret']:.2f}")
            writer.grab_frame()
            score += int(d["points"])
    return len(decisions)


def write_episode_gif(path: str | Path, run: dict[str, Any], decisions: Sequence[dict[str, Any]],
                      start: int = 0, max_frames: int = GIF_MAX_FRAMES,
                      fps: float = GIF_FPS) -> tuple[int, int, int]:
    """``show RUN --gif``: animate at most ``max_frames`` of an episode's ``decisions`` from
    index ``start``, titled by the run's label (else its id), the score counted from the
    episode's start. Returns (frames, first step, last step)."""
    shown = decisions[start:start + max_frames]
    start_score = sum(int(d["points"]) for d in decisions[:start])
    frames = episode_gif(shown, path, fps=fps, title=run["label"] or run["run_id"],
                         start_score=start_score)
    return frames, int(shown[0]["step"]), int(shown[-1]["step"])
