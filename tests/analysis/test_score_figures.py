"""The score-against-horizon figure groups runs by their stored configs (everything but H),
draws the teachers as reference lines, and is written only when a series has two H."""

from __future__ import annotations

import json

import pytest
from helpers import run_cli

from difftetris_cli.analysis import table as TB
from difftetris_cli.analysis.figures.horizon import horizon_series, write_horizon_figure
from difftetris_cli.runs.registry import Registry


@pytest.fixture(scope="module")
def db(tmp_path_factory):
    path = tmp_path_factory.mktemp("hz") / "runs.db"
    common = ["--episodes", "2", "--max-steps", "12", "--db", str(path), "--format", "json"]
    runs = [
        ["--denoiser", "v2", "--K", "4", "--H", "2", "--rerank", "score", "--tail", "leaf",
         "--label", "same label"],
        ["--denoiser", "v2", "--K", "4", "--H", "3", "--rerank", "score", "--tail", "leaf",
         "--label", "same label"],
        ["--denoiser", "v2", "--K", "4", "--H", "3", "--rerank", "eltetris",
         "--label", "same label"],  # another series with one H: not drawn
        ["--planner", "expert", "--expert-eval", "tetris"],
        ["--planner", "expert", "--expert-eval", "tetris", "--tetris-weights", "surface"],
        ["--denoiser", "v2", "--K", "4", "--H", "2", "--rerank", "mpc"],
        ["--denoiser", "v2", "--K", "4", "--H", "3", "--rerank", "mpc", "--gamma", "0.8"],
        ["--denoiser", "v2", "--K", "4", "--H", "4", "--rerank", "mpc"],
        ["--denoiser", "v2", "--K", "4", "--H", "3", "--rerank", "score", "--tail", "leaf",
         "--tetris-weights", "surface"],  # other weights: its own series, one H, not drawn
    ]
    for argv in runs:
        from difftetris_cli.cli import main

        try:
            main(["eval", *argv, *common])
        except SystemExit as exc:
            assert exc.code in (0, None)
    return path


def test_series_are_grouped_by_config_not_label(db):
    with Registry(db, create=False) as reg:
        runs = TB.eval_runs(reg)
        series, teachers = horizon_series(reg, runs)
    # the score pair, and the mpc runs of one discount (H=3 has another: not drawn)
    assert len(series) == 2
    score = next(v for k, v in series.items() if "score" in k and "causal" in k)
    assert [r["H"] for r in score] == [2, 3]
    assert all("weights" not in k for k in series)
    assert [r["label"] for r in score] == ["same label", "same label"]  # not the surface run
    mpc = next(k for k in series if "mpc" in k)
    assert "critic dqn" in mpc and [r["H"] for r in series[mpc]] == [2, 4]
    assert [t["name"] for t in teachers] == ["expert (tetris), seed 0, 2 episodes",
                                             "expert (tetris, weights surface), seed 0, "
                                             "2 episodes"]


def test_the_figure_is_written_by_report(db, tmp_path, capsys):
    out = tmp_path / "figs"
    code, _, err = run_cli(["report", "--db", str(db), "--all", "--figures", str(out)], capsys)
    assert code == 0, err
    assert (out / "score_horizon.png").stat().st_size > 10_000


def test_no_series_no_figure(db, tmp_path):
    with Registry(db, create=False) as reg:
        runs = [r for r in TB.eval_runs(reg) if json.loads(r["config"]).get("H") != 2]
        assert write_horizon_figure(reg, runs, tmp_path / "x.png") is None


def _row(h: int, mean: float) -> dict:
    return {"H": h, "mean": mean, "ci_low": 0.9 * mean, "ci_high": 1.1 * mean,
            "tetris_share": 0.5}


def test_a_zoom_panel_appears_where_the_score_axis_is_logarithmic():
    from difftetris_cli.analysis.figures.horizon import horizon_figure

    near = {"near": [_row(2, 8000.0), _row(4, 7500.0)]}
    far = {**near, "far": [_row(2, 40.0), _row(4, 20.0)]}
    teacher = [{**_row(0, 7900.0), "name": "teacher"}]
    assert len(horizon_figure(near, teacher).axes) == 2
    fig = horizon_figure(far, teacher)
    assert len(fig.axes) == 3 and fig.axes[0].get_yscale() == "log"
    zoom = fig.axes[1]
    assert zoom.get_yscale() == "linear"
    assert len(zoom.containers) == 1  # only the series near the best is drawn there
    assert 5000 < zoom.get_ylim()[0] < 7500
