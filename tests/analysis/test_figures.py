"""The report's figures: labels legible when points crowd (none overlap, none outside the
axes); each figure's data, picked by configuration and architecture (never by label);
the training curves of registry runs and of the shipped checkpoints' sidecars."""

from __future__ import annotations

import hashlib
import json

import numpy as np
import pytest

from difftetris_cli import weights as W
from difftetris_cli.analysis import figures as F
from difftetris_cli.analysis import table as TB
from difftetris_cli.analysis.figures import frontier, new_figure, place_labels
from difftetris_cli.errors import UserError
from difftetris_cli.game import engine as T
from difftetris_cli.runs.registry import Registry


def test_crowded_labels_do_not_overlap():
    fig, (ax,) = new_figure(1, width=6.0, height=4.0)
    xs = [20.0, 21.0, 22.0, 23.0, 60.0, 61.0, 300.0, 310.0]
    ys = [4.0, 4.1, 3.9, 4.0, 2.0, 2.05, 5.0, 5.0]
    ax.plot(xs, ys, "o")
    ax.set_xscale("log")
    ax.set_ylim(0, 7)
    ax.set_xlim(10, 600)
    anns = place_labels(ax, list(zip(xs, ys, strict=True)), [f"Mask + Heur run {i}"
                                                             for i in range(len(xs))])
    renderer = fig.canvas.get_renderer()
    boxes = [a.get_window_extent(renderer) for a in anns]
    frame = ax.get_window_extent(renderer)
    for i, a in enumerate(boxes):
        assert frame.x0 <= a.x0 and a.x1 <= frame.x1 and frame.y0 <= a.y0 and a.y1 <= frame.y1
        for b in boxes[i + 1:]:
            assert not a.overlaps(b)


# ---------------------------------------------------------------------------- the figures' data
def _sha(path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def _config(denoiser, constraint="mask", rerank="heuristic", H=8, K=64, cap=300, **extra):
    return {"planner": "diffusion", "denoiser": denoiser, "constraint": constraint,
            "rerank": rerank, "H": H, "K": K, "max_steps": cap} | extra


def add_run(reg: Registry, label, config, episodes, ms=10.0) -> str:
    """An eval run whose episodes are (score, termination), one decision each."""
    run_id = reg.start_run("eval", config, label=label)
    for ep, (score, term) in enumerate(episodes):
        game = T.TetrisGame(0, ep, 2000)
        action = int(np.flatnonzero(game.valid_actions())[0])
        row = {"run_id": run_id, "episode": ep, "step": 0, "piece": game.piece,
               "next_piece": game.next_piece, "board": T.pack_board_bytes(game.board),
               "action": action, "chosen": 0, "n_usable": 1, "masked_fraction": 0.4,
               "rollout_scores": np.zeros(1, "<f4").tobytes(), "dqn_values": None,
               "regret": 0.0, "latency_ms": ms, "lines": 0, "points": 0}
        reg.write_episode({"run_id": run_id, "episode": ep, "seed": 0, "score": score,
                           "lines": 0, "steps": 1, "termination": term}, [row])
    reg.set_status(run_id, "complete")
    return run_id


V2_SHA = _sha(W.DENOISERS["v2"])
LOST, CAP = "game_over", "max_steps"


@pytest.fixture(scope="module")
def reg(tmp_path_factory):
    """v1 and v2 runs of the paper's configurations; labels that lie about the
    architecture; a v2 checkpoint passed by path."""
    reg = Registry(tmp_path_factory.mktemp("fig") / "runs.db")
    ids = {
        "v1_nomask": add_run(reg, "No Mask + Heur", _config("v1", "none"),
                             [(10, LOST), (14, LOST)], ms=90),
        "v1_mask": add_run(reg, "Mask + Heur", _config("v1"), [(20, LOST), (30, LOST)], ms=95),
        "v1_k16": add_run(reg, "Mask + Heur (K=16)", _config("v1", K=16),
                          [(12, LOST), (14, LOST)], ms=60),
        "v1_dqn": add_run(reg, "v2 Mask + DQN (H=8)", _config("v1", rerank="dqn"),
                          [(8, LOST), (9, LOST)], ms=100),  # its label says v2: it is not
        "v2_mask": add_run(reg, "mine", _config("/elsewhere/model.safetensors",
                                                denoiser_sha256=V2_SHA),
                           [(900, CAP), (700, LOST), (880, CAP), (860, CAP)], ms=12),
        "v2_k16": add_run(reg, "v2 K=16", _config("v2", K=16), [(500, CAP), (200, LOST)], ms=8),
        "v2_nomask": add_run(reg, "v2 No Mask", _config("v2", "none", arch="causal"),
                             [(5, LOST), (7, LOST)], ms=9),
        "expert": add_run(reg, None, {"planner": "expert", "max_steps": 300},
                          [(1500, CAP), (1600, CAP)], ms=4),
    }
    yield reg, ids
    reg.close()


@pytest.fixture(scope="module")
def rows(reg):
    registry, ids = reg
    return {key: row for key, row in zip(ids, F.figure_rows(
        registry, [registry.get_run(i) for i in ids.values()]), strict=True)}


def test_the_architecture_comes_from_the_config_never_the_label(reg, rows):
    assert rows["v1_dqn"]["arch"] == "maskgit"      # labelled "v2 ...": played v1
    assert rows["v2_mask"]["arch"] == "causal"      # a path and a label that says nothing
    assert rows["v2_k16"]["arch"] == rows["v2_nomask"]["arch"] == "causal"
    assert rows["expert"]["arch"] is None
    assert F.arch_name("maskgit") == "v1 (maskgit)" and F.arch_name("causal") == "v2 (causal)"


def test_share_at_the_cap_and_its_interval(rows):
    r = rows["v2_mask"]
    assert r["pct_cap"] == 75.0 and r["cap"] == 300
    assert 0.0 <= r["pct_cap_low"] <= 75.0 <= r["pct_cap_high"] <= 100.0
    assert rows["v1_mask"]["pct_cap"] == 0.0 and rows["expert"]["pct_cap"] == 100.0


def _suptitle(fig) -> str:
    return fig._suptitle.get_text()


def test_masking_figure_one_panel_per_architecture_picked_by_configuration(rows):
    fig = F.masking_figure(list(rows.values()))
    assert "?" in _suptitle(fig)
    axes = [ax for ax in fig.axes if ax.patches]
    assert [ax.get_title().split("  ")[0] for ax in axes] == ["v1 (maskgit)", "v2 (causal)"]
    heights = [[round(p.get_height(), 6) for p in ax.patches] for ax in axes]
    # v1: no mask 12, mask 25 (K=64, not the K=16 run), DQN 8.5; v2: 6, 835, no DQN run
    assert heights == [[12.0, 25.0, 8.5], [6.0, 835.0, 0.0]]
    ticks = [t.get_text() for t in axes[1].get_xticklabels()]
    assert "75% at cap, n=4" in ticks[1] and "(not run)" in ticks[2]


def test_frontier_puts_tens_and_hundreds_on_one_readable_axis(rows):
    usable = frontier._frontier_usable(list(rows.values()))
    fig = F.frontier_figure(list(rows.values()))
    assert "?" in _suptitle(fig)
    ax_mean, ax_cap, ax_key = fig.axes
    assert ax_mean.get_yscale() == "log" and ax_mean.get_xscale() == "log"
    low, high = ax_mean.get_ylim()
    assert low <= min(r["ci_low"] for r in usable) and high >= max(r["ci_high"] for r in usable)
    assert "cap" in ax_cap.get_title() and "> 0" not in ax_cap.get_title()
    # the right panel plots the share at the cap of every run, in the key's order
    ys = [c.lines[0].get_ydata()[0] for c in ax_cap.containers]
    assert ys == [r["pct_cap"] for r in usable]
    # every run is numbered in both panels, and named (with its figures) in the key
    key = "\n".join(t.get_text() for t in ax_key.texts)
    for i, r in enumerate(usable):
        assert f"{i + 1:>2}" in key and (r["label"] or r["run_id"])[:24] in key
    assert "v1 (maskgit)" in key and "v2 (causal)" in key
    renderer = fig.canvas.get_renderer()
    for ax in (ax_mean, ax_cap):
        numbers = [t for t in ax.texts if t.get_text().isdigit()]
        assert sorted(int(t.get_text()) for t in numbers) == list(range(1, len(usable) + 1))
        boxes = [t.get_window_extent(renderer) for t in numbers]
        frame = ax.get_window_extent(renderer)
        for i, a in enumerate(boxes):
            assert frame.x0 <= a.x0 and a.x1 <= frame.x1 and frame.y0 <= a.y0 <= frame.y1
            assert not any(a.overlaps(b) for b in boxes[i + 1:])


def test_a_run_that_scores_zero_keeps_a_log_axis_with_zero(rows):
    zero = dict(rows["v1_mask"], mean=0.0, ci_low=0.0, ci_high=0.0, label="zero")
    fig = F.frontier_figure(list(rows.values()) + [zero])
    assert fig.axes[0].get_yscale() == "symlog" and fig.axes[0].get_ylim()[0] == 0.0


def test_k_scaling_draws_each_architecture(rows):
    fig = F.k_scaling_figure(list(rows.values()))
    assert "?" in _suptitle(fig)
    ax_mean, ax_ms = fig.axes
    means = {c.get_label(): list(c.lines[0].get_ydata()) for c in ax_mean.containers}
    assert means == {"v1 (maskgit)": [13.0, 25.0], "v2 (causal)": [350.0, 835.0]}
    assert ax_ms.get_yscale() == "log"


def test_no_matching_run_is_said_in_the_picture(rows):
    fig = F.masking_figure([rows["expert"]])
    assert "no run in the registry" in fig.axes[0].texts[0].get_text()


# ---------------------------------------------------------------------------- training curves
def _train_run(reg: Registry, command, points, artifact=None, kind="dqn") -> str:
    run_id = reg.start_run(command, {"seed": 0})
    for step, values in points:
        reg.add_metrics(run_id, step, values)
    if artifact is not None:
        reg.add_artifact(artifact, kind, run_id)
    reg.set_status(run_id, "complete")
    return run_id


def test_shipped_curves_are_the_sidecars_history():
    curves = {c.name.split(" (")[0]: c for c in F.shipped_curves()}
    for name in ("v1", "v2"):
        history = json.loads(W.DENOISERS[name].with_suffix(".json").read_text())["history"]
        c = curves[f"shipped {name}"]
        assert c.kind == "denoiser"
        assert c.series["val_loss"] == [(float(h["epoch"]), h["val_loss"]) for h in history]
    dqn = json.loads(W.CRITICS["dqn"].with_suffix(".json").read_text())
    c = curves["shipped dqn"]
    if "history" not in dqn:  # the sidecar keeps the last interval only: one point
        step = float(dqn["metrics"]["transitions"])
        assert c.series["loss"] == [(step, dqn["metrics"]["loss"])]
        assert c.name.endswith("final interval only")


def test_registry_curves_and_a_run_that_trained_a_shipped_checkpoint(tmp_path):
    reg = Registry(tmp_path / "train.db")
    try:
        mine = tmp_path / "critic.safetensors"
        mine.write_bytes(b"not the shipped one")
        a = _train_run(reg, "train-dqn", [(100, {"loss": 2.0, "epsilon": 0.5}),
                                          (200, {"loss": 1.5, "q_mean": 3.0})], mine)
        b = _train_run(reg, "train-denoiser", [(1, {"train_loss": 3.0, "val_first_acc": 0.2}),
                                               (2, {"train_loss": 2.5, "new_metric": 7.0})])
        c = _train_run(reg, "train-dqn", [(10_000, {"loss": 0.9})], W.CRITICS["dqn"])
        _train_run(reg, "train-dqn", [])  # no metrics: left out
        curves = F.registry_curves(reg)
        assert [x.name for x in curves[:2]] == [
            f"{a}: critic.safetensors (sha256 {_sha(mine)[:8]})", b]
        assert curves[0].series["loss"] == [(100.0, 2.0), (200.0, 1.5)]
        assert curves[1].kind == "denoiser"
        assert curves[2].name == f"shipped dqn (dqn.safetensors): run {c}"
        assert [x.name for x in F.registry_curves(reg, [b])] == [b]
        # the shipped critic's run stands in for its sidecar
        merged = curves + F.shipped_curves(x.sha256 for x in curves)
        assert sum(x.name.startswith("shipped dqn") for x in merged) == 1
        fig = F.training_figure(merged)
        assert "?" in _suptitle(fig)
        titles = [ax.get_title() for ax in fig.axes]
        for title in ("Loss (lower is better)", "Held-out first-action accuracy",
                      "TD loss of the updates", "Critic's value: mean Q(s, a)", "new_metric"):
            assert title in titles
        assert not any("epsilon" in t for t in titles)
        td = fig.axes[titles.index("TD loss of the updates")]
        assert [list(line.get_ydata()) for line in td.lines][0] == [2.0, 1.5]
    finally:
        reg.close()


def test_registry_curves_refuse_what_is_not_a_training_run(reg, tmp_path):
    registry, ids = reg
    with pytest.raises(UserError, match="not a training run"):
        F.registry_curves(registry, [ids["v1_mask"]])
    with pytest.raises(UserError, match="no training run with id"):
        F.registry_curves(registry, ["train-nope"])
    with pytest.raises(UserError, match="no training run with metrics"):
        F.write_training_curves(tmp_path / "x.png", registry)
    assert TB.select_runs(registry)  # eval runs alone draw no curves, but still report
