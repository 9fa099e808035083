"""The eval config's home: numeric validation before any write, strict stored configs and
checkpoint configs, a hash that does not depend on where the checkout lies, and the
canonical, atomic checkpoint writer."""

from __future__ import annotations

import json
import shutil
import struct
from pathlib import Path

import pytest
import torch
from helpers import connect, run_cli, run_ids, snapshot, tiny_denoiser

from difftetris_cli import weights
from difftetris_cli.errors import UserError
from difftetris_cli.evaluation.config import EvalConfig
from difftetris_cli.planning.checkpoints import CheckpointError
from difftetris_cli.planning.maskgit.model import (
    DenoiserConfig,
    PlanDenoiser,
    load_denoiser,
    save_denoiser,
)

HUGE = "99999999999999999999"


@pytest.fixture
def ckpt(tmp_path) -> Path:
    return tiny_denoiser(tmp_path / "d.safetensors")


BAD = [
    ("eval", ["--seed", HUGE], "--seed"),
    ("eval", ["--seed", "-1"], "--seed"),
    ("eval", ["--max-steps", HUGE], "--max-steps"),
    ("eval", ["--episodes", "10000000000"], "--episodes"),
    ("eval", ["--K", "100000000"], "--K"),
    ("eval", ["--H", "1000"], "--H"),
    ("eval", ["--S", "0"], "--S"),
    ("eval", ["--tau", "nan"], "--tau"),
    ("eval", ["--tau", "inf"], "--tau"),
    ("eval", ["--alpha", "nan"], "--alpha"),
    ("eval", ["--death-penalty", "inf"], "--death-penalty"),
    ("eval", ["--death-penalty", "-1"], "--death-penalty"),
    ("eval", ["--workers", "-1"], "--workers"),
    ("eval", ["--threads", "100000"], "--threads"),
    ("gen-data", ["--seed", HUGE], "--seed"),
    ("gen-data", ["--episodes", "0"], "--episodes"),
    ("gen-data", ["--top-pct", "nan"], "--top-pct"),
    ("gen-data", ["--death-penalty", "nan"], "--death-penalty"),
    ("gen-data", ["--max-steps", HUGE], "--max-steps"),
    ("train-dqn", ["--seed", HUGE], "--seed"),
    ("train-dqn", ["--gamma", "nan"], "--gamma"),
    ("train-dqn", ["--lr", "inf"], "--lr"),
    ("train-dqn", ["--steps", HUGE], "--steps"),
    ("train-denoiser", ["--seed", HUGE], "--seed"),
    ("train-denoiser", ["--lr", "nan"], "--lr"),
    ("train-denoiser", ["--dropout", "1.5"], "--dropout"),
    ("train-denoiser", ["--heads", "3"], "--heads"),
    ("bench", ["--seed", HUGE], "--seed"),
    ("bench", ["--tau", "nan"], "--tau"),
    ("bench", ["--K", "0"], "--K"),
]


@pytest.mark.parametrize("command, extra, flag", BAD, ids=[f"{c}{''.join(e)}" for c, e, _ in BAD])
def test_numeric_options_are_checked_before_any_write(tmp_path, ckpt, capsys, command, extra,
                                                      flag):
    db = tmp_path / "runs.db"
    base = {"eval": ["eval", "--denoiser", ckpt, "--episodes", "1", "--max-steps", "2"],
            "gen-data": ["gen-data", "--episodes", "1", "--out", tmp_path / "t.npz"],
            "train-dqn": ["train-dqn", "--out", tmp_path / "q.safetensors"],
            "train-denoiser": ["train-denoiser", "--data", tmp_path / "none.npz",
                               "--out", tmp_path / "o.safetensors"],
            "bench": ["bench", "--denoiser", ckpt, "--decisions", "1"]}[command]
    before = snapshot(tmp_path)
    code, out, err = run_cli([*base, *extra, "--db", db] if command != "bench"
                             else [*base, *extra], capsys)
    lines = err.strip().splitlines()
    assert code == 2, err
    assert len(lines) == 1 and lines[0].startswith("Error: ") and flag in lines[0], err
    assert "Traceback" not in err and out == ""
    assert snapshot(tmp_path) == before  # no registry, no run row, no file


def test_stored_config_with_unknown_keys_is_refused():
    good = EvalConfig().to_dict()
    assert EvalConfig.from_dict(good) == EvalConfig()
    assert EvalConfig.from_dict(good | {"extra": {}}) == EvalConfig()  # retired, empty
    with pytest.raises(UserError, match="does not know: frobnicate"):
        EvalConfig.from_dict(good | {"frobnicate": 1})
    with pytest.raises(UserError, match="extra"):
        EvalConfig.from_dict(good | {"extra": {"x": 1}})


def test_resume_refuses_a_stored_config_it_does_not_know(tmp_path, ckpt, capsys):
    db = tmp_path / "runs.db"
    assert run_cli(["eval", "--denoiser", ckpt, "--episodes", "2", "--max-steps", "3",
                    "--db", db], capsys)[0] == 0
    (run_id,) = run_ids(db)
    con = connect(db)
    with con:
        cfg = json.loads(con.execute("SELECT config FROM runs").fetchone()[0])
        con.execute("UPDATE runs SET status = 'interrupted', config = ?",
                    [json.dumps(cfg | {"future_option": True})])
    con.close()
    code, _, err = run_cli(["eval", "--resume", run_id, "--db", db], capsys)
    assert code == 2 and "future_option" in err and len(err.strip().splitlines()) == 1


def test_config_hash_does_not_depend_on_where_the_checkout_lies(tmp_path, ckpt, capsys):
    other = tmp_path / "clone" / "weights" / "d.safetensors"
    other.parent.mkdir(parents=True)
    shutil.copy(ckpt, other)
    db = tmp_path / "runs.db"
    for path in (ckpt, other):
        assert run_cli(["eval", "--denoiser", path, "--episodes", "1", "--max-steps", "2",
                        "--db", db], capsys)[0] == 0
    con = connect(db)
    rows = con.execute("SELECT config, config_hash FROM runs ORDER BY rowid").fetchall()
    con.close()
    assert rows[0][1] == rows[1][1]
    assert [json.loads(c)["denoiser"] for c, _ in rows] == [str(ckpt), str(other)]
    # a different checkpoint is a different experiment
    third = tiny_denoiser(tmp_path / "e.safetensors", seed=9)
    assert run_cli(["eval", "--denoiser", third, "--episodes", "1", "--max-steps", "2",
                    "--db", db], capsys)[0] == 0
    con = connect(db)
    hashes = [h for (h,) in con.execute("SELECT config_hash FROM runs ORDER BY rowid")]
    con.close()
    assert hashes[2] != hashes[0]


def test_shipped_names_resolve_and_are_recorded(tmp_path, capsys):
    db = tmp_path / "runs.db"
    assert run_cli(["eval", "--denoiser", "v1", "--episodes", "1", "--max-steps", "2",
                    "--db", db], capsys)[0] == 0
    con = connect(db)
    cfg = json.loads(con.execute("SELECT config FROM runs").fetchone()[0])
    con.close()
    assert cfg["denoiser"] == "v1"
    from difftetris_cli.runs.registry import sha256_file

    assert cfg["denoiser_sha256"] == sha256_file(weights.DENOISERS["v1"])


def _header(path: Path) -> dict:
    data = path.read_bytes()
    n = struct.unpack("<Q", data[:8])[0]
    return json.loads(data[8:8 + n])


def test_checkpoint_writes_are_canonical_and_atomic(tmp_path):
    torch.manual_seed(0)
    model = PlanDenoiser(DenoiserConfig(horizon=2, d_model=16, n_layers=1, n_heads=2, d_ff=16))
    a, b = tmp_path / "a.safetensors", tmp_path / "b.safetensors"
    save_denoiser(model, a, {"z": 1, "a": 2}, "f" * 64)
    save_denoiser(model, b, {"a": 2, "z": 1}, "f" * 64)
    assert a.read_bytes() == b.read_bytes()
    raw = a.read_bytes()[8:8 + struct.unpack("<Q", a.read_bytes()[:8])[0]]
    keys = list(json.loads(raw)["__metadata__"])
    assert keys == sorted(keys)
    assert not list(tmp_path.glob("*.tmp"))


def test_checkpoint_config_with_unknown_keys_is_refused(tmp_path):
    from safetensors.torch import save_file

    torch.manual_seed(0)
    model = PlanDenoiser(DenoiserConfig(horizon=2, d_model=16, n_layers=1, n_heads=2, d_ff=16))
    path = tmp_path / "m.safetensors"
    save_denoiser(model, path, {}, None)
    meta = _header(path)["__metadata__"]
    meta["config"] = json.dumps(json.loads(meta["config"]) | {"rope": True})
    from safetensors.torch import load_file

    save_file(load_file(str(path)), str(path), metadata=meta)
    with pytest.raises(CheckpointError, match="does not know: rope"):
        load_denoiser(path)


def test_shipped_checkpoints_still_load_with_their_recorded_sha256():
    from difftetris_cli.planning.critic import load_critic, load_dqn
    from difftetris_cli.runs.registry import sha256_file

    for name, path in weights.DENOISERS.items():
        if name == "v1":
            model, meta = load_denoiser(path)
            side = json.loads(Path(path).with_suffix(".json").read_text())
            assert side["dataset_sha256"] == meta["dataset_sha256"]
    for name, path in weights.CRITICS.items():
        load_dqn(path)
        side = json.loads(path.with_suffix(".json").read_text())
        assert side["sha256"] == sha256_file(path), name
        critic = load_critic(path)  # what mpc sums is what the sidecar says it learned
        assert (critic.reward, critic.gamma) == (side["config"]["reward"],
                                                 side["config"]["gamma"]), name
    points = json.loads(weights.CRITICS["points"].with_suffix(".json").read_text())
    assert points["config"]["reward"] == "points" and points["config"]["demos_sha256"]


def test_execution_options_are_out_of_the_config_hash(tmp_path, capsys):
    """workers, threads, backend, address, device and label never change a decision: two
    configs that differ only in them hash the same, in the config and in the registry
    (the Ray tests check it too, but they skip without Ray). A decision option does
    change the hash."""
    from dataclasses import replace

    base = EvalConfig(denoiser="v1", denoiser_sha256="a" * 64, seed=3)
    other = replace(base, workers=4, threads=3, backend="ray", address="10.0.0.7:6379",
                    device="cuda", label="elsewhere")
    assert base.hash_dict() == other.hash_dict()
    assert replace(base, seed=4).hash_dict() != base.hash_dict()
    assert replace(base, K=base.K + 1).hash_dict() != base.hash_dict()

    db = tmp_path / "runs.db"
    expert = ["eval", "--planner", "expert", "--episodes", "1", "--max-steps", "3", "--db", db]
    assert run_cli(expert, capsys)[0] == 0
    assert run_cli([*expert, "--workers", "2", "--threads", "2", "--label", "x"], capsys)[0] == 0
    conn = connect(db)
    hashes = [r[0] for r in conn.execute("SELECT config_hash FROM runs ORDER BY rowid")]
    conn.close()
    assert len(hashes) == 2 and hashes[0] == hashes[1]


def test_the_tuned_teacher_weights_are_recorded_and_hashed(tmp_path, capsys):
    """A run that plays by the tetris evaluation records the weights file's sha256 and its
    hash covers it; a run that does not keeps no such entry and hashes as before."""
    import hashlib

    from difftetris_cli.game.expert import tetris_weights_path

    db = tmp_path / "r.db"
    for argv in (["--planner", "expert", "--expert-eval", "tetris"],
                 ["--planner", "expert", "--expert-eval", "eltetris"]):
        code, _, err = run_cli(["eval", *argv, "--episodes", "1", "--max-steps", "3",
                                "--db", db], capsys)
        assert code == 0, err
    con = connect(db)
    rows = [json.loads(c) for (c,) in con.execute("SELECT config FROM runs ORDER BY rowid")]
    digest = hashlib.sha256(Path(str(tetris_weights_path())).read_bytes()).hexdigest()
    assert rows[0]["teacher_sha256"] == digest and rows[1]["teacher_sha256"] is None
    cfg = EvalConfig.from_dict(rows[0])
    other = EvalConfig.from_dict(rows[0] | {"teacher_sha256": "0" * 64})
    assert cfg.hash_dict() != other.hash_dict()
    assert "teacher_sha256" not in EvalConfig.from_dict(rows[1]).hash_dict()
