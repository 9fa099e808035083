"""``eval --tetris-weights FILE``: another ``tetris`` evaluation for the teacher and
``--rerank score``, recorded by its sha256 (the path is where it lies, not what it is).

* a byte-for-byte copy of the shipped file plays exactly the shipped run and hashes the
  same; a file with other weights plays other decisions and hashes differently;
* the option is refused, one line and exit 2, where nothing plays by the evaluation, and
  for a missing or unreadable file;
* a resumed run goes on with the file it started with, and refuses one that changed;
* ``build_planner`` sets the process' evaluation from the config each time, so a run
  without the option after one with it plays by the shipped weights again.
"""

from __future__ import annotations

import json
import shutil

import pytest
from helpers import COMPARED, connect, eval_run_id, records, run_cli

from difftetris_cli.evaluation.config import EvalConfig, build_planner
from difftetris_cli.game.expert import (
    TETRIS_TERMS,
    tetris_params,
    tetris_weights_path,
    use_tetris_weights,
)
from difftetris_cli.runs.registry import sha256_file

COMMON = ["eval", "--planner", "expert", "--expert-eval", "tetris", "--episodes", "2",
          "--max-steps", "40", "--seed", "3", "--workers", "1", "--format", "json"]


@pytest.fixture(autouse=True)
def _shipped_evaluation_after():
    yield
    use_tetris_weights(None)


def other_weights(path):
    """A weights file that plays differently: clears pay nothing, holes cost a lot."""
    doc = json.loads(tetris_weights_path().read_text())
    doc["evaluation"]["weights"]["points"] = 0.0
    doc["evaluation"]["weights"]["holes"] = -80.0
    path.write_text(json.dumps(doc))
    return path


def run(capsys, db, *extra):
    return eval_run_id([*COMMON, "--db", db, *extra], capsys)


def stored(db, run_id):
    con = connect(db)
    cfg, digest = con.execute("SELECT config, config_hash FROM runs WHERE run_id = ?",
                              [run_id]).fetchone()
    con.close()
    return json.loads(cfg), digest


def test_a_copy_plays_the_shipped_run_and_other_weights_play_otherwise(tmp_path, capsys):
    db = tmp_path / "runs.db"
    copy = tmp_path / "copy.json"
    shutil.copyfile(str(tetris_weights_path()), copy)
    other = other_weights(tmp_path / "other.json")
    shipped = run(capsys, db)
    same = run(capsys, db, "--tetris-weights", copy)
    changed = run(capsys, db, "--tetris-weights", other)
    (cfg_s, hash_s), (cfg_c, hash_c), (cfg_o, hash_o) = (stored(db, r) for r in
                                                         (shipped, same, changed))
    assert records(db, same) == records(db, shipped)
    assert hash_c == hash_s and cfg_c["tetris_weights"] == str(copy)
    assert cfg_c["teacher_sha256"] == cfg_s["teacher_sha256"] == sha256_file(copy)
    assert cfg_o["teacher_sha256"] == sha256_file(other) != cfg_s["teacher_sha256"]
    assert hash_o != hash_s
    at = COMPARED.index("action")
    actions = [[d[at] for d in records(db, r)[1]] for r in (shipped, changed)]
    assert actions[0] != actions[1]


@pytest.mark.parametrize("case", ["not played", "missing", "not json", "not weights"])
def test_refused_in_one_line(tmp_path, capsys, case):
    db = tmp_path / "runs.db"
    path = tmp_path / "w.json"
    argv = [*COMMON, "--db", db, "--tetris-weights", path]
    if case == "not played":
        shutil.copyfile(str(tetris_weights_path()), path)
        argv[argv.index("tetris")] = "eltetris"
    elif case == "not json":
        path.write_text("{")
    elif case == "not weights":
        path.write_text(json.dumps({"evaluation": {"weights": {"holes": -1.0}}}))
    code, out, err = run_cli(argv, capsys)
    assert code == 2 and out == ""
    assert err.startswith("Error:") and len(err.strip().splitlines()) == 1
    assert "Traceback" not in err and ("tetris" in err)
    assert not db.exists() or connect(db).execute("SELECT count(*) FROM runs").fetchone()[0] == 0


def unfinish(db, run_id):
    """Make a finished run look interrupted after its first episode."""
    con = connect(db)
    con.execute("UPDATE runs SET status = 'interrupted', finished_at = NULL WHERE run_id = ?",
                [run_id])
    for table in ("episodes", "decisions"):
        con.execute(f"DELETE FROM {table} WHERE run_id = ? AND episode = 1", [run_id])
    con.commit()
    con.close()


def test_resume_keeps_the_file_and_refuses_a_changed_one(tmp_path, capsys):
    db = tmp_path / "runs.db"
    other = other_weights(tmp_path / "other.json")
    run_id = run(capsys, db, "--tetris-weights", other)
    whole = records(db, run_id)
    unfinish(db, run_id)
    code, _, err = run_cli(["eval", "--resume", run_id, "--db", db], capsys)
    assert code == 0, err
    assert records(db, run_id) == whole  # played by the file, not the shipped weights
    unfinish(db, run_id)
    doc = json.loads(other.read_text())
    doc["evaluation"]["weights"]["holes"] = -81.0
    other.write_text(json.dumps(doc))
    code, _, err = run_cli(["eval", "--resume", run_id, "--db", db], capsys)
    assert code == 2 and "refusing to resume" in err and len(err.strip().splitlines()) == 1


def test_build_planner_sets_the_evaluation_each_time(tmp_path):
    other = other_weights(tmp_path / "other.json")
    shipped = tetris_params()
    build_planner(EvalConfig(planner="expert", expert_eval="tetris", tetris_weights=str(other)))
    assert tetris_params().weights != shipped.weights
    w = dict(zip(TETRIS_TERMS, tetris_params().weights, strict=True))
    assert (w["points"], w["holes"]) == (0.0, -80.0)
    build_planner(EvalConfig(planner="expert", expert_eval="tetris"))
    assert tetris_params() == shipped


def test_the_shipped_surface_evaluation_by_name(tmp_path, capsys):
    """``--tetris-weights surface`` is the package's tetris_surface_weights.json: recorded
    under its name with that file's sha256, its surface terms in play, and the command the
    registry writes for the run replays its config hash."""
    from difftetris_cli.evaluation.config import eval_command
    from difftetris_cli.game.expert import tetris_weights_file

    path = tetris_weights_file("surface")
    assert path.endswith("tetris_surface_weights.json")
    params = use_tetris_weights("surface")
    assert params.surface and params != use_tetris_weights(None)
    db = tmp_path / "runs.db"
    run_id = run(capsys, db, "--tetris-weights", "surface")
    cfg, digest = stored(db, run_id)
    assert cfg["tetris_weights"] == "surface" and cfg["teacher_sha256"] == sha256_file(path)
    command = eval_command(EvalConfig.from_dict(cfg))
    assert "--tetris-weights surface" in command
    code, out, err = run_cli([*command.split()[1:], "--db", db, "--format", "json"], capsys)
    assert code == 0, err
    assert stored(db, json.loads(out)["run_id"])[1] == digest
