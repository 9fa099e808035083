"""``report --training-curves`` and ``report --figures`` with training runs: the CLI around
``analysis.figures.training`` (the curves' data is checked in
tests/analysis/test_figures.py)."""

from __future__ import annotations

import numpy as np
from helpers import run_cli

from difftetris_cli.game import engine as T
from difftetris_cli.runs.registry import Registry

PNG = b"\x89PNG\r\n\x1a\n"


def _registry(path, with_metrics: bool = True) -> dict[str, str]:
    """One eval run (one episode, one decision) and one train-dqn run."""
    reg = Registry(path)
    try:
        ev = reg.start_run("eval", {"planner": "diffusion", "denoiser": "v1", "constraint":
                                    "mask", "rerank": "heuristic", "H": 8, "K": 4,
                                    "max_steps": 5}, label="Mask + Heur")
        game = T.TetrisGame(0, 0, 5)
        row = {"run_id": ev, "episode": 0, "step": 0, "piece": game.piece,
               "next_piece": game.next_piece, "board": T.pack_board_bytes(game.board),
               "action": int(np.flatnonzero(game.valid_actions())[0]), "chosen": 0,
               "n_usable": 1, "masked_fraction": 0.0, "rollout_scores":
               np.zeros(4, "<f4").tobytes(), "dqn_values": None, "regret": 0.0,
               "latency_ms": 3.0, "lines": 0, "points": 0}
        reg.write_episode({"run_id": ev, "episode": 0, "seed": 0, "score": 0, "lines": 0,
                           "steps": 1, "termination": "game_over"}, [row])
        reg.set_status(ev, "complete")
        tr = reg.start_run("train-dqn", {"seed": 0})
        if with_metrics:
            for step in (1000, 2000, 3000):
                reg.add_metrics(tr, step, {"loss": 1.0 / step, "episode_score": step / 100})
        reg.set_status(tr, "complete")
    finally:
        reg.close()
    return {"eval": ev, "train": tr}


def _one_line_error(code, out, err) -> str:
    assert code == 2 and out == ""
    lines = err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("Error: "), err
    return lines[0]


def test_figures_add_the_training_curves_when_there_are_some(tmp_path, capsys):
    for with_metrics, expected in ((True, 4), (False, 3)):
        db = tmp_path / f"{with_metrics}.db"
        _registry(db, with_metrics)
        out_dir = tmp_path / f"figs{with_metrics}"
        code, out, err = run_cli(["report", "--db", db, "--figures", out_dir], capsys)
        assert code == 0, err
        names = sorted(p.name for p in out_dir.iterdir())
        assert len(names) == expected
        assert ("training_curves.png" in names) == with_metrics
        assert all((out_dir / n).read_bytes()[:8] == PNG for n in names)
        assert "| Mask + Heur |" in out  # the table is still printed


def test_training_curves_of_a_registry_and_of_the_shipped_checkpoints(tmp_path, capsys):
    db = tmp_path / "runs.db"
    ids = _registry(db)
    png = tmp_path / "curves.png"
    code, out, err = run_cli(["report", "--db", db, "--training-curves", png], capsys)
    assert code == 0 and out == "" and f"wrote {png}" in err
    assert png.read_bytes()[:8] == PNG
    png.unlink()
    code, _, err = run_cli(["report", "--db", db, "--training-curves", png, "--run",
                            ids["train"], "--shipped"], capsys)
    assert code == 0, err
    assert png.read_bytes()[:8] == PNG
    # only the sidecars: no registry needed
    alone = tmp_path / "shipped.svg"
    code, _, err = run_cli(["report", "--db", tmp_path / "missing.db", "--training-curves",
                            alone, "--shipped"], capsys)
    assert code == 0, err
    assert alone.read_text().lstrip().startswith("<?xml")
    assert not (tmp_path / "missing.db").exists()


def test_training_curves_bad_input_is_one_line(tmp_path, capsys):
    db = tmp_path / "runs.db"
    ids = _registry(db)
    png = tmp_path / "c.png"
    msg = _one_line_error(*run_cli(["report", "--db", db, "--training-curves", png, "--run",
                                    ids["eval"]], capsys))
    assert "not a training run" in msg
    msg = _one_line_error(*run_cli(["report", "--db", db, "--shipped"], capsys))
    assert "--shipped goes with --training-curves" in msg
    msg = _one_line_error(*run_cli(["report", "--db", db, "--training-curves",
                                    tmp_path / "c.txt"], capsys))
    assert ".png, .svg or .pdf" in msg
    msg = _one_line_error(*run_cli(["report", "--db", db, "--training-curves", png,
                                    "--figures", tmp_path / "f"], capsys))
    assert "--figures" in msg
    msg = _one_line_error(*run_cli(["report", "--db", db, "--training-curves",
                                    tmp_path / "no" / "c.png"], capsys))
    assert "folder that exists" in msg
    _one_line_error(*run_cli(["report", "--db", tmp_path / "missing.db",
                              "--training-curves", png], capsys))
    empty = tmp_path / "empty.db"
    _registry(empty, with_metrics=False)
    msg = _one_line_error(*run_cli(["report", "--db", empty, "--training-curves", png],
                                   capsys))
    assert "no training run with metrics" in msg and "--shipped" in msg
    assert not png.exists()
