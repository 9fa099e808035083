"""``--device``: cpu is the reference and the default, ``auto`` picks the best device this
machine has (cpu here), and a device it lacks is one line on stderr, exit 2, nothing written.
The device is kept in the stored config and left out of the config hash."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import torch
from helpers import connect, records, run_cli, run_ids, snapshot, tiny_denoiser
from safetensors.torch import load_file

from difftetris_cli.errors import OptionError
from difftetris_cli.planning.device import DEVICES, resolve_device


def _available(name: str) -> bool:
    try:
        resolve_device(name)
    except OptionError:
        return False
    return True


MISSING = [d for d in ("cuda", "mps") if not _available(d)]
"""The GPU devices this machine lacks (both, on the CPU-only machines the tests run on)."""
CPU_ONLY = len(MISSING) == 2
TINY_DQN = ["--steps", "96", "--num-envs", "4", "--replay-size", "64", "--batch-size", "8",
            "--learning-starts", "16", "--target-sync", "5", "--metrics-interval", "48",
            "--max-steps", "20", "--conv-channels", "2", "--row-channels", "1",
            "--col-channels", "4", "--piece-emb", "2", "--hidden", "4"]
TINY_NET = ["--epochs", "1", "--batch-size", "16", "--d-model", "16", "--layers", "1",
            "--heads", "2", "--ff", "32", "--threads", "1"]


def _configs(db: Path) -> list[tuple[dict, str]]:
    con = connect(db)
    try:
        return [(json.loads(r["config"]), r["config_hash"])
                for r in con.execute("SELECT config, config_hash FROM runs ORDER BY rowid")]
    finally:
        con.close()


# ---------------------------------------------------------------------------- resolution
def test_resolve_device_names_and_refusals(monkeypatch):
    assert DEVICES == ("cpu", "cuda", "mps", "auto")
    assert resolve_device("cpu") == torch.device("cpu")
    with pytest.raises(OptionError, match="must be one of cpu, cuda, mps, auto"):
        resolve_device("tpu")
    for name in MISSING:
        with pytest.raises(OptionError) as info:
            resolve_device(name)
        msg = info.value.as_flag()
        assert msg.startswith(f"--device {name}: this torch build ({torch.__version__})")
        assert "\n" not in msg
    # auto: cuda, else mps, else cpu (the availability checks patched)
    monkeypatch.setattr(torch.version, "cuda", "12.4")
    monkeypatch.setattr(torch.cuda, "is_available", lambda: True)
    assert resolve_device("auto") == torch.device("cuda")
    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
    monkeypatch.setattr(torch.backends.mps, "is_built", lambda: True)
    monkeypatch.setattr(torch.backends.mps, "is_available", lambda: True)
    assert resolve_device("auto") == torch.device("mps")
    monkeypatch.setattr(torch.backends.mps, "is_available", lambda: False)
    assert resolve_device("auto") == torch.device("cpu")


# ---------------------------------------------------------------------------- refusals
@pytest.mark.parametrize("device", [*MISSING, "tpu"])
@pytest.mark.parametrize("command", ["eval", "bench", "train-denoiser", "train-dqn"])
def test_a_missing_or_unknown_device_is_one_line_exit_2_and_writes_nothing(
        tmp_path, dataset, capsys, command, device):
    ckpt = tiny_denoiser(tmp_path / "d.safetensors")
    db = tmp_path / "runs.db"
    argv = {"eval": ["eval", "--denoiser", ckpt, "--episodes", "1", "--max-steps", "2",
                     "--db", db],
            "bench": ["bench", "--denoiser", ckpt, "--decisions", "1", "--K", "4", "--H", "4",
                      "--no-sequential"],
            "train-denoiser": ["train-denoiser", "--data", dataset, *TINY_NET,
                               "--out", tmp_path / "o.safetensors", "--db", db],
            "train-dqn": ["train-dqn", *TINY_DQN, "--out", tmp_path / "q.safetensors",
                          "--db", db]}[command]
    before = snapshot(tmp_path)
    code, out, err = run_cli([*argv, "--device", device], capsys)
    lines = err.strip().splitlines()
    assert code == 2, err
    expected = ("Error: --device must be one of cpu, cuda, mps, auto (got 'tpu')"
                if device == "tpu" else f"Error: --device {device}: this torch build")
    assert len(lines) == 1 and lines[0].startswith(expected), err
    assert "Traceback" not in err and out == ""
    assert snapshot(tmp_path) == before  # no registry, no run row, no checkpoint


# ---------------------------------------------------------------------------- cpu and auto
def test_eval_on_cpu_and_auto_records_what_the_default_records(tmp_path, capsys):
    ckpt = tiny_denoiser(tmp_path / "d.safetensors")
    db = tmp_path / "runs.db"
    base = ["eval", "--denoiser", ckpt, "--episodes", "1", "--max-steps", "4", "--K", "8",
            "--H", "4", "--rerank", "hybrid", "--db", db]  # the denoiser and the critic
    for extra in ([], ["--device", "cpu"], ["--device", "auto"]):
        code, _, err = run_cli([*base, *extra], capsys)
        assert code == 0, err
    ids = run_ids(db)
    reference = records(db, ids[0])
    assert reference[1]  # decisions were recorded
    assert all(records(db, run_id) == reference for run_id in ids[1:])
    (c0, h0), (c1, h1), (c2, h2) = _configs(db)
    assert (c0["device"], c1["device"], c2["device"]) == ("cpu", "cpu", "auto")
    assert h0 == h1 == h2  # kept in the config, out of its hash
    for device in MISSING:  # an existing registry is left as it was
        assert run_cli([*base, "--device", device], capsys)[0] == 2
        assert run_ids(db) == ids


def test_resume_takes_the_device_from_its_command_line(tmp_path, capsys):
    """A run started on a GPU machine resumes here on the CPU (the device is execution
    only, like --threads)."""
    ckpt = tiny_denoiser(tmp_path / "d.safetensors")
    db = tmp_path / "runs.db"
    assert run_cli(["eval", "--denoiser", ckpt, "--episodes", "2", "--max-steps", "3",
                    "--K", "4", "--H", "4", "--db", db], capsys)[0] == 0
    (run_id,) = run_ids(db)
    done = records(db, run_id)
    con = connect(db)
    with con:
        cfg = json.loads(con.execute("SELECT config FROM runs").fetchone()[0])
        con.execute("UPDATE runs SET status = 'interrupted', config = ?",
                    [json.dumps(cfg | {"device": "cuda"})])
        con.execute("DELETE FROM decisions WHERE episode = 1")
        con.execute("DELETE FROM episodes WHERE episode = 1")
    con.close()
    code, _, err = run_cli(["eval", "--resume", run_id, "--device", "auto", "--db", db], capsys)
    assert code == 0, err
    assert "ignoring" not in err
    assert records(db, run_id) == done


def test_bench_on_auto_is_the_cpu_bench(tmp_path, capsys):
    ckpt = tiny_denoiser(tmp_path / "d.safetensors")
    base = ["bench", "--denoiser", ckpt, "--decisions", "2", "--K", "8", "--H", "4",
            "--no-sequential", "--json"]
    out = {}
    for device in ("cpu", "auto"):
        code, stdout, err = run_cli([*base, "--device", device], capsys)
        assert code == 0, err
        out[device] = json.loads(stdout.strip().splitlines()[-1])
    assert out["cpu"]["device"] == "cpu" and out["auto"]["device"] == "cpu"
    assert out["cpu"]["decisions_digest"] == out["auto"]["decisions_digest"]


@pytest.mark.skipif(not CPU_ONLY, reason="auto is a GPU on this machine")
def test_train_dqn_on_auto_writes_the_default_bytes(tmp_path, capsys):
    db, out = tmp_path / "runs.db", tmp_path / "q.safetensors"
    written = []
    for extra in ([], ["--device", "auto"]):  # the same --out: the same config but the device
        code, _, err = run_cli(["train-dqn", *TINY_DQN, "--out", out, "--db", db, *extra],
                               capsys)
        assert code == 0, err
        written.append(out.read_bytes())
    assert written[0] == written[1]
    (c0, h0), (c1, h1) = _configs(db)
    assert (c0["device"], c1["device"]) == ("cpu", "auto") and h0 == h1
    sidecar = json.loads(out.with_suffix(".json").read_text())
    assert sidecar["config"]["device"] == "auto"


@pytest.mark.skipif(not CPU_ONLY, reason="auto is a GPU on this machine")
@pytest.mark.parametrize("arch", ["v1", "v2"])
def test_train_denoiser_on_auto_trains_the_default_weights(tmp_path, dataset, capsys, arch):
    db, out = tmp_path / "runs.db", tmp_path / "d.safetensors"
    weights = []
    for extra in ([], ["--device", "auto"]):
        code, _, err = run_cli(["train-denoiser", "--arch", arch, "--data", dataset, *TINY_NET,
                                "--out", out, "--db", db, *extra], capsys)
        assert code == 0, err
        weights.append(load_file(out))
    a, b = weights
    assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)
    (c0, h0), (c1, h1) = _configs(db)
    assert (c0["device"], c1["device"]) == ("cpu", "auto") and h0 == h1


def test_every_command_documents_the_option(capsys):
    for command in ("eval", "bench", "train-denoiser", "train-dqn"):
        code, out, _ = run_cli([command, "--help"], capsys)
        flat = "".join(out.split())  # the help is wrapped to the terminal's width
        assert code == 0 and "--device" in out, command
        assert "outofitshash" in flat and "docs/device.md" in flat, command
