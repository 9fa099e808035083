"""``show RUN``: one recorded episode read from the registry, the decision a step names,
and that decision drawn for a terminal (Rich): the board before it, the pieces, the chosen
placement, the top candidates' rollout and critic scores, the regret."""

from __future__ import annotations

import json
from typing import Any

import numpy as np

from ..errors import UserError
from ..game import engine as T
from ..game.engine import action_text, placement
from .statistics import decode_scores
from .table import decision_rows, get_eval_run, recorded_episodes

SHOW_TOP = 5
"""Candidates ``show`` lists (by rollout score) unless ``--top`` says otherwise."""


def load_episode(registry, run_id: str, episode: int) -> tuple[dict[str, Any], list[dict]]:
    """The eval run's row and the episode's decision rows (step order), or a UserError."""
    run = get_eval_run(registry, run_id)
    decisions = decision_rows(registry, run_id, episode)
    if not decisions:
        recorded = recorded_episodes(registry, run_id)
        span = f"{recorded[0]}..{recorded[-1]}" if recorded else "none"
        raise UserError(f"episode {episode} is not recorded for run {run_id} "
                        f"(recorded episodes: {span})")
    return run, decisions


def piece_shape(piece: int) -> list[str]:
    """The piece in its spawn rotation, one text line per row (two characters a cell)."""
    shape = T.ROTATIONS[piece][0]
    return ["".join("██" if c else "  " for c in row) for row in shape]


def render_decision(run: dict[str, Any], episode_row: dict[str, Any] | None,
                    decisions: list[dict], index: int, top: int = SHOW_TOP):
    """A Rich renderable of decision ``decisions[index]``."""
    from rich.console import Group
    from rich.panel import Panel
    from rich.table import Table
    from rich.text import Text

    d = decisions[index]
    board = T.unpack_board_bytes(d["board"])
    piece, nxt, action = int(d["piece"]), int(d["next_piece"]), int(d["action"])
    sim = placement(board, piece, action)

    grid = Text()
    cleared = set(sim.get("cleared", []))
    for y in range(T.ROWS):
        grid.append("│", style="grey50")
        for x in range(T.COLS):
            if sim["feasible"] and sim["cells"][y, x]:
                grid.append("▓▓", style="bold black on yellow")
            elif board[y, x]:
                grid.append("██", style="grey70")
            else:
                grid.append(" ·", style="grey35")
        grid.append("│", style="grey50")
        grid.append(" ◀" if y in cleared else "  ", style="bold green")
        grid.append("\n")
    grid.append("└" + "──" * T.COLS + "┘", style="grey50")

    cfg = json.loads(run["config"] or "{}")
    info = Table.grid(padding=(0, 1))
    info.add_column(style="bold")
    info.add_column()
    info.add_row("run", run["run_id"])
    info.add_row("label", run["label"] or "(none)")
    info.add_row("decision", f"episode {d['episode']}, step {d['step']} "
                 f"({index + 1}/{len(decisions)})")
    if episode_row is not None:
        info.add_row("episode", f"score {episode_row['score']}, {episode_row['steps']} steps, "
                     f"{episode_row['termination']}")
    info.add_row("piece", f"{T.PIECE_NAMES[piece]}    next {T.PIECE_NAMES[nxt]}")
    shapes = Text()
    cur_shape, next_shape = piece_shape(piece), piece_shape(nxt)
    for i in range(max(len(cur_shape), len(next_shape))):
        a = cur_shape[i] if i < len(cur_shape) else ""
        b = next_shape[i] if i < len(next_shape) else ""
        shapes.append(f"{a:<10}", style="yellow")
        shapes.append(f"{b}\n", style="cyan")
    info.add_row("", shapes)
    if sim["feasible"]:
        played = f"{action} ({action_text(action)}), highlighted ▓▓"
        played += f"; {sim['lines']} line(s) (◀), {d['points']} points"
    else:
        played = f"{action} ({action_text(action)}): infeasible, the planner failed to act"
    info.add_row("action", played)
    k = len(d["rollout_scores"]) // 4
    info.add_row("candidates", f"K={k}, usable {d['n_usable']}")
    info.add_row("masked", f"{100 * d['masked_fraction']:.1f}% of logits per step")
    info.add_row("latency", f"{d['latency_ms']:.1f} ms")
    info.add_row("regret", f"{d['regret']:.4g}")

    rollout = decode_scores([d["rollout_scores"]])[0]
    critic = decode_scores([d["dqn_values"]])[0] if d["dqn_values"] is not None else None
    chosen = int(d["chosen"])
    finite = np.flatnonzero(np.isfinite(rollout))
    ranked = list(finite[np.argsort(-rollout[finite], kind="stable")][:top])
    if 0 <= chosen < k and chosen not in ranked:
        ranked.append(chosen)
    is_expert = cfg.get("planner") == "expert"
    cands = Table(title=f"top {len(ranked)} candidates by rollout score", title_justify="left")
    cands.add_column("k", justify="right")
    if is_expert:
        cands.add_column("action")
    cands.add_column("rollout", justify="right")
    cands.add_column("critic", justify="right")
    cands.add_column("")
    best = ranked[0] if ranked else None
    for c in ranked:
        mark = " ".join(m for m, on in (("chosen", c == chosen), ("best", c == best)) if on)
        cells = [str(c)]
        if is_expert:
            cells.append(action_text(int(c)))
        cells.append(f"{rollout[c]:.3f}")
        cells.append("—" if critic is None or not np.isfinite(critic[c]) else f"{critic[c]:.3f}")
        cells.append(mark)
        cands.add_row(*cells, style="bold" if c == chosen else None)

    layout = Table.grid(padding=(0, 3))
    layout.add_row(grid, info)
    return Panel(Group(layout, cands), title="difftetris show", expand=False)


def step_index(decisions: list[dict], step: int | None, run_id: str, episode: int) -> int:
    """The index in ``decisions`` of the decision at ``step`` (the first when None), or a
    UserError naming the recorded steps."""
    steps = [int(d["step"]) for d in decisions]
    if step is None:
        return 0
    if step in steps:
        return steps.index(step)
    raise UserError(f"step {step} is not recorded for episode {episode} of run {run_id} "
                    f"(recorded steps: {steps[0]}..{steps[-1]})")
