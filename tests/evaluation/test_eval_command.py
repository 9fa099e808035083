"""``eval_command``: the command line a stored config describes replays it (the same config
hash), names its denoiser, and writes only the options of the denoiser's architecture."""

from __future__ import annotations

import json
import shlex

import pytest
from helpers import connect, run_cli

from difftetris_cli.evaluation.config import EvalConfig, eval_command

RUNS = [
    ["--denoiser", "v1", "--K", "4", "--H", "2", "--S", "3", "--constraint", "none"],
    ["--denoiser", "v1", "--K", "4", "--H", "2", "--rerank", "hybrid", "--alpha", "0.1"],
    ["--denoiser", "v2", "--K", "4", "--H", "3", "--futures", "2", "--tail", "leaf"],
    ["--denoiser", "v2", "--K", "4", "--H", "2", "--rerank", "mpc", "--gamma", "0.8"],
    ["--planner", "expert", "--expert-eval", "heuristic"],
    ["--planner", "dqn", "--death-penalty", "50"],
]


def _last(db) -> tuple[dict, str]:
    con = connect(db)
    config, digest = con.execute("SELECT config, config_hash FROM runs ORDER BY rowid DESC "
                                 "LIMIT 1").fetchone()
    return json.loads(config), digest


@pytest.mark.parametrize("argv", RUNS, ids=lambda a: " ".join(a))
def test_the_command_replays_the_config(tmp_path, capsys, argv):
    db = tmp_path / "runs.db"
    common = ["--episodes", "1", "--max-steps", "3", "--seed", "5", "--db", str(db)]
    code, _, err = run_cli(["eval", *argv, *common], capsys)
    assert code == 0, err
    config, digest = _last(db)
    command = shlex.split(eval_command(EvalConfig.from_dict(config)))
    assert command[:2] == ["difftetris", "eval"]
    if "--denoiser" in argv:
        assert command[command.index("--denoiser") + 1] == argv[argv.index("--denoiser") + 1]
    code, _, err = run_cli([*command[1:], "--db", str(db)], capsys)
    assert code == 0, err
    again, again_digest = _last(db)
    assert again_digest == digest


def test_only_the_architectures_own_options_are_written():
    v1 = eval_command(EvalConfig(denoiser="v1", arch="maskgit"))
    v2 = eval_command(EvalConfig(denoiser="v2", arch="causal"))
    assert "--S" in v1 and "--futures" not in v1 and "--tail" not in v1
    assert "--S" not in v2 and "--compile" not in v2 and "--futures" in v2
    assert "--precision fp32" in v2  # the causal decode has its own precision (fp32, bf16)
    expert = eval_command(EvalConfig(planner="expert"))
    assert "--denoiser" not in expert and "--K" not in expert and "--expert-eval" in expert
