"""``training_curves.png`` (``report --training-curves``, and ``report --figures`` when the
registry holds training runs with metrics): did training converge? The per-epoch (plan
models) and per-interval (critic) metrics of training runs, from the registry's
``metrics`` table or the shipped checkpoints' JSON sidecars.
"""

from __future__ import annotations

import json
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from ... import weights as W
from ...errors import UserError
from ...runs.registry import Registry
from .common import ReportFigure, blank_figure, save

TRAINING_FIGURE = "training_curves.png"
"""What ``report --figures`` also writes when the registry holds training runs with metrics."""

TRAINING_COMMANDS = {"train-denoiser": "denoiser", "train-dqn": "dqn"}
"""Training commands whose runs have curves, and the kind of checkpoint each makes."""
X_LABELS = {"denoiser": "epoch", "dqn": "transitions (placements, all training games)"}
ROW_TITLES = {
    "denoiser": "Plan models: does held-out loss fall and first-action accuracy rise?",
    "dqn": "DQN critic: does the TD loss settle, and do its training games last longer?",
}
CURVE_KEYS: dict[str, dict[str, tuple[str, str, str]]] = {
    "denoiser": {
        "train_loss": ("loss", "-", "train loss"),
        "val_loss": ("loss", "--", "held-out loss"),
        "val_first_nll": ("loss", ":", "held-out first-action NLL"),
        "val_first_accuracy": ("accuracy", "-", "top-1, masked"),
        "val_first_acc_masked": ("accuracy", "-", "top-1, masked"),
        "val_first_accuracy_unmasked": ("accuracy", ":", "top-1, unmasked"),
        "val_first_acc": ("accuracy", ":", "top-1, unmasked"),
        "val_first_top5": ("accuracy", "--", "top-5, masked"),
        "val_first_top10": ("accuracy", "-.", "top-10, masked"),
    },
    "dqn": {
        "loss": ("td", "-", "TD loss (Huber)"),
        "q_mean": ("q", "-", "mean Q(s, a) of the trained batches"),
        "episode_score": ("score", "-", "mean score"),
        "episode_length": ("length", "-", "mean placements"),
    },
}
"""key -> (panel, line style, legend text) of each kind's known metrics."""
PANEL_TITLES = {
    "loss": "Loss (lower is better)",
    "accuracy": "Held-out first-action accuracy",
    "td": "TD loss of the updates",
    "q": "Critic's value: mean Q(s, a)",
    "score": "Return: training games' mean score",
    "length": "Training games' mean length (placements)",
}
BOOKKEEPING = {"seconds", "epoch", "lr", "epsilon", "episodes", "updates", "transitions",
               "recent_score", "recent_length", "val_first_top1"}
"""Metrics not drawn: clocks, schedules, counters, and top-1 (the masked accuracy again)."""


@dataclass
class Curves:
    """One training run's metrics: ``series[key]`` is a list of (step, value)."""

    name: str
    kind: str
    series: dict[str, list[tuple[float, float]]] = field(default_factory=dict)
    sha256: str | None = None


def _shipped_names() -> dict[str, str]:
    """sha256 -> display name of every shipped checkpoint (from its sidecar)."""
    out = {}
    for table in (W.DENOISERS, W.CRITICS):
        for name, path in table.items():
            sidecar = _read_sidecar(path)
            if sidecar.get("sha256"):
                out[sidecar["sha256"]] = f"shipped {name} ({path.name})"
    return out


def _read_sidecar(path: Path) -> dict[str, Any]:
    try:
        data = json.loads(Path(path).with_suffix(".json").read_text())
    except (OSError, ValueError):
        return {}
    return data if isinstance(data, dict) else {}


def registry_curves(registry: Registry, run_ids: Sequence[str] = ()) -> list[Curves]:
    """The curves of training runs: ``run_ids`` (each must be a train-denoiser or
    train-dqn run), else every training run with metrics, oldest first. A run whose
    checkpoint has a shipped file's sha256 is named after it."""
    if run_ids:
        runs = []
        for rid in run_ids:
            run = registry.get_run(rid)
            if run is None:
                raise UserError(f"no training run with id {rid!r} in {registry.path}")
            if run["command"] not in TRAINING_COMMANDS:
                raise UserError(f"run {rid} is a {run['command']} run, not a training run "
                                f"({', '.join(TRAINING_COMMANDS)})")
            runs.append(run)
    else:
        runs = [r for r in registry.runs() if r["command"] in TRAINING_COMMANDS]
    shipped = _shipped_names()
    out = []
    for run in runs:
        curves = Curves(run["run_id"], TRAINING_COMMANDS[run["command"]])
        for m in registry.db.query("SELECT step, key, value FROM metrics WHERE run_id = ? "
                                   "ORDER BY step, rowid", [run["run_id"]]):
            curves.series.setdefault(m["key"], []).append((float(m["step"]), m["value"]))
        if not curves.series:
            if run_ids:
                raise UserError(f"training run {run['run_id']} has no metrics in "
                                f"{registry.path}")
            continue
        made = list(registry.db.query(
            "SELECT sha256, path FROM artifacts WHERE run_id = ? AND kind = ? ORDER BY rowid",
            [run["run_id"], curves.kind]))
        if made:
            curves.sha256 = made[-1]["sha256"]
            curves.name += f": {Path(made[-1]['path']).name} (sha256 {curves.sha256[:8]})"
        if curves.sha256 in shipped:
            curves.name = f"{shipped[curves.sha256]}: run {run['run_id']}"
        out.append(curves)
    return out


def shipped_curves(skip_sha256: Iterable[str | None] = ()) -> list[Curves]:
    """The shipped checkpoints' curves from their JSON sidecars: a denoiser's ``history``
    (one row per epoch), a critic's ``history`` where it has one, else its final
    ``metrics`` (one point). Checkpoints whose sha256 is in ``skip_sha256`` are left out
    (their run's full curves come from a registry)."""
    skip = set(skip_sha256)
    out = []
    for kind, table in (("denoiser", W.DENOISERS), ("dqn", W.CRITICS)):
        for name, path in table.items():
            sidecar = _read_sidecar(path)
            if not sidecar or sidecar.get("sha256") in skip:
                continue
            curves = Curves(f"shipped {name} ({path.name})", kind, sha256=sidecar.get("sha256"))
            history = sidecar.get("history")
            if not isinstance(history, list):
                final = sidecar.get("metrics")
                history = [final] if isinstance(final, dict) else []
                if history:
                    curves.name += ": final interval only"
            x_key = "epoch" if kind == "denoiser" else "transitions"
            for i, row in enumerate(history):
                x = float(row.get(x_key, i + 1))
                for key, value in row.items():
                    if key != x_key and isinstance(value, int | float):
                        curves.series.setdefault(key, []).append((x, float(value)))
            if curves.series:
                out.append(curves)
    return out


def _panels(kind: str, curves: Sequence[Curves]) -> list[str]:
    """The panels of one kind's row: the known ones that have data, then one per unknown
    metric (anything a newer trainer records is drawn, not dropped)."""
    known = CURVE_KEYS[kind]
    keys = {k for c in curves for k in c.series if k not in BOOKKEEPING}
    panels = list(dict.fromkeys(known[k][0] for k in known if k in keys))
    return panels + sorted(k for k in keys if k not in known)


def training_figure(curves: Sequence[Curves]):
    """One row of panels per kind of checkpoint (plan models, critic): one colour per run
    (the row's legend), one line style per metric (each panel's legend)."""
    import matplotlib
    from matplotlib.lines import Line2D
    from matplotlib.ticker import FuncFormatter, PercentFormatter

    kinds = [k for k in ("denoiser", "dqn") if any(c.kind == k for c in curves)]
    if not kinds:
        raise UserError("no training run with metrics to draw")
    rows = [(k, _panels(k, [c for c in curves if c.kind == k])) for k in kinds]
    fig = blank_figure(15.0, 4.3 * len(rows) + 0.5)
    fig.set_layout_engine("constrained")
    subfigs = fig.subfigures(len(rows), 1) if len(rows) > 1 else [fig.subfigures(1, 1)]
    palette = matplotlib.colormaps["tab10"].colors
    colors = {id(c): palette[i % len(palette)] for i, c in enumerate(curves)}
    for sub, (kind, panels) in zip(subfigs, rows, strict=True):
        mine = [c for c in curves if c.kind == kind]
        known = CURVE_KEYS[kind]
        sub.suptitle(ROW_TITLES[kind], fontsize=10, fontweight="bold")
        axes = sub.subplots(1, len(panels), squeeze=False)[0]
        for ax, panel in zip(axes, panels, strict=True):
            styles: dict[str, str] = {}
            for c in mine:
                order = [k for k in known if k in c.series] + sorted(
                    k for k in c.series if k not in known)
                for key, pts in ((k, c.series[k]) for k in order):
                    where, style, text = known.get(key, (key, "-", key))
                    if where != panel or key in BOOKKEEPING:
                        continue
                    styles.setdefault(text, style)
                    xs, ys = zip(*pts, strict=True)
                    ax.plot(xs, ys, ls=style, color=colors[id(c)], lw=1.4,
                            marker="o" if len(pts) <= 30 else None, ms=3.5)
            ax.set_title(PANEL_TITLES.get(panel, panel), fontsize=9)
            ax.set_xlabel(X_LABELS[kind], fontsize=8)
            ax.tick_params(labelsize=7)
            ax.grid(alpha=0.3)
            if all(len(c.series.get(k, ())) <= 1 for c in mine for k in c.series):
                ax.set_xlim(left=0)  # a final value alone: where it lies in training
            if kind == "dqn":
                ax.xaxis.set_major_formatter(FuncFormatter(
                    lambda v, _: f"{v / 1000:g}k" if v else "0"))
            if panel == "accuracy":
                ax.yaxis.set_major_formatter(PercentFormatter(1.0, decimals=0))
            if len(styles) > 1:
                ax.legend(handles=[Line2D([], [], ls=st, color="0.35", label=text)
                                   for text, st in styles.items()], fontsize=7, loc="best")
        sub.legend(handles=[Line2D([], [], color=colors[id(c)], marker="o", ms=4,
                                   label=c.name) for c in mine],
                   loc="outside lower center", ncol=min(3, len(mine)), fontsize=7.5,
                   frameon=False)
    fig.suptitle("Did training converge? Learning curves of the plan models and the critic",
                 fontsize=11)
    return fig


def training_curves(curves: Sequence[Curves], path: str | Path) -> Path:
    """Draw ``training_figure`` into ``path`` (a PNG); return the path."""
    return save(training_figure(curves), path)


def write_training_curves(path: str | Path, registry: Registry | None = None,
                          run_ids: Sequence[str] = (), shipped: bool = False) -> Path:
    """``report --training-curves``: the registry's training runs (``run_ids``, else all
    with metrics) and, with ``shipped``, the shipped checkpoints' sidecars (a registry run
    of a shipped checkpoint replaces its sidecar)."""
    curves = registry_curves(registry, run_ids) if registry is not None else []
    if shipped:
        curves = curves + shipped_curves(c.sha256 for c in curves)
    if not curves:
        where = f" in {registry.path}" if registry is not None else ""
        raise UserError(f"no training run with metrics{where}; train with `difftetris "
                        "train-denoiser` or `train-dqn`, or add --shipped")
    return training_curves(curves, path)


def _write_report(registry: Registry, runs: Sequence[dict[str, Any]],
                  rows: list[dict[str, Any]], path: Path) -> Path | None:
    """``report --figures``: every training run of the registry with metrics, if any."""
    curves = registry_curves(registry)
    return training_curves(curves, path) if curves else None


FIGURE = ReportFigure(TRAINING_FIGURE, _write_report)

