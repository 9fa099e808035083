"""Three guards of ``evaluation.config`` no other test reached:

* ``build_planner`` refuses an option of the other architecture in a config it is handed
  (a stored or resumed config never passes through ``resolve_checkpoints``' check);
* a diffusion run reranked by ``score`` plays by the tuned teacher weights, so it records
  their sha256 and its hash covers it;
* ``eval_command`` writes only flags ``difftetris eval`` has (parsed by the real command,
  not run), and the command it writes for a ``score`` run replays the same config hash.
"""

from __future__ import annotations

import hashlib
import json
import shlex
from pathlib import Path

import pytest
import typer
from helpers import connect, run_cli

from difftetris_cli.cli import app as cli_app  # the Typer app (cli.__init__ exports it)
from difftetris_cli.errors import OptionError
from difftetris_cli.evaluation.config import EvalConfig, build_planner, eval_command
from difftetris_cli.game.expert import tetris_weights_path
from difftetris_cli.runs.registry import Registry, sha256_file
from difftetris_cli.weights import resolve

TEACHER = hashlib.sha256(Path(str(tetris_weights_path())).read_bytes()).hexdigest()


def parse_only(command: str) -> dict:
    """The options ``command`` (``difftetris <cmd> ...``) gives, parsed by the real Typer
    app without running it; an unknown option raises click's ``NoSuchOption``."""
    argv = shlex.split(command)
    assert argv[0] == "difftetris"
    group = typer.main.get_command(cli_app)
    cmd = group.commands[argv[1]]
    return cmd.make_context(argv[1], argv[2:]).params


# --------------------------------------------------------------------------- build_planner
@pytest.mark.parametrize("denoiser,arch,option", [
    ("v2", "causal", {"S": 3}),
    ("v1", "maskgit", {"futures": 3}),
    ("v1", "maskgit", {"tail": "leaf"}),
    ("v1", "maskgit", {"rerank": "score"}),
], ids=lambda v: json.dumps(v) if isinstance(v, dict) else str(v))
def test_build_planner_refuses_the_other_architectures_option(denoiser, arch, option):
    cfg = EvalConfig(denoiser=denoiser, arch=arch, K=4, H=2, **option)
    (name,) = option
    with pytest.raises(OptionError) as err:
        build_planner(cfg)
    assert err.value.args and name in str(err.value) + repr(err.value.args)
    ok = EvalConfig(denoiser=denoiser, arch=arch, K=4, H=2)
    assert build_planner(ok) is not None  # the same config without it builds


def test_a_resumed_run_with_the_other_architectures_option_is_refused(tmp_path, capsys):
    """A stored v2 config that carries ``--S`` (written by hand, as an older
    version or an edited registry could): ``--resume`` refuses it in one line and writes
    nothing."""
    db = tmp_path / "runs.db"
    cfg = EvalConfig(denoiser="v2", arch="causal", K=4, H=2, episodes=2, max_steps=3, S=3)
    cfg.denoiser_sha256 = sha256_file(resolve("v2", "denoiser"))
    with Registry(db) as reg:
        run_id = reg.start_run("eval", cfg.to_dict(), label="stored")
    before = db.read_bytes()
    code, out, err = run_cli(["eval", "--resume", run_id, "--db", db], capsys)
    assert code == 2 and out == ""
    lines = err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("Error: ") and "--S" in lines[0]
    con = connect(db)
    assert con.execute("SELECT COUNT(*) FROM episodes").fetchone()[0] == 0
    assert con.execute("SELECT status FROM runs").fetchone()[0] == "running"
    con.close()
    assert db.read_bytes() == before


# --------------------------------------------------------------------------- teacher weights
def test_a_score_reranked_diffusion_run_records_and_hashes_the_teacher(tmp_path, capsys):
    """v2 with ``--rerank score`` (and, for contrast, ``--rerank eltetris``): the score run
    records the weights file's sha256, its hash covers it, and the command
    ``eval_command`` writes for it parses, names no ``--teacher-sha256`` and replays the
    same config hash."""
    db = tmp_path / "runs.db"
    common = ["--denoiser", "v2", "--K", "4", "--H", "2", "--episodes", "1",
              "--max-steps", "3", "--db", db]
    for rerank in ("score", "eltetris"):
        code, _, err = run_cli(["eval", "--rerank", rerank, *common], capsys)
        assert code == 0, err
    con = connect(db)
    stored = [(json.loads(c), h) for c, h in
              con.execute("SELECT config, config_hash FROM runs ORDER BY rowid")]
    con.close()
    (score, score_hash), (plain, _) = stored
    assert score["teacher_sha256"] == TEACHER and plain["teacher_sha256"] is None
    cfg = EvalConfig.from_dict(score)
    assert cfg.hash_dict()["teacher_sha256"] == TEACHER
    assert EvalConfig.from_dict(score | {"teacher_sha256": "0" * 64}).hash_dict() \
        != cfg.hash_dict()
    assert "teacher_sha256" not in EvalConfig.from_dict(plain).hash_dict()
    command = eval_command(cfg)
    assert "--teacher-sha256" not in command
    assert parse_only(command)["rerank"] == "score"
    code, _, err = run_cli([*shlex.split(command)[1:], "--db", db], capsys)
    assert code == 0, err
    con = connect(db)
    (again,) = con.execute("SELECT config_hash FROM runs ORDER BY rowid DESC LIMIT 1").fetchone()
    con.close()
    assert again == score_hash


# --------------------------------------------------------------------------- eval_command
@pytest.mark.parametrize("cfg", [
    EvalConfig(planner="expert", expert_eval="tetris", teacher_sha256=TEACHER),
    EvalConfig(denoiser="v2", arch="causal", rerank="score", tail="expectimax",
               teacher_sha256=TEACHER, denoiser_sha256="1" * 64, dataset_sha256="2" * 64),
    EvalConfig(denoiser="v1", arch="maskgit", rerank="dqn", dqn="dqn", dqn_sha256="3" * 64,
               S=3, label="a label"),
    EvalConfig(planner="dqn", dqn="dqn", dqn_sha256="3" * 64, death_penalty=50.0),
    EvalConfig(planner="expert", expert_eval="tetris", tetris_weights="/some/w.json",
               teacher_sha256="4" * 64),
], ids=["expert-tetris", "v2-score", "v1-dqn", "dqn", "expert-tetris-weights"])
def test_eval_command_writes_only_flags_eval_has(cfg):
    """Every flag of the command parses with the real ``eval`` command; none of the
    recorded digests (which no option sets) is written."""
    command = eval_command(cfg)
    params = parse_only(command)
    for digest in ("--teacher-sha256", "--denoiser-sha256", "--dqn-sha256",
                   "--dataset-sha256", "--arch"):
        assert digest not in shlex.split(command)
    assert params["episodes"] == cfg.episodes and params["seed"] == cfg.seed
    assert params["tetris_weights"] == cfg.tetris_weights
