"""Training is reproducible on one machine: the same command writes the same checkpoint
bytes, for a tiny configuration of each of the four trainings of the Makefile (``make
denoiser``, ``make dqn``, ``make dqn-points``, ``make denoiser-tetris``). A checkpoint holds
no timings, run id, output path or machine path (``checkpoints.reproducible_train``); the
sidecar keeps them, with the machine (CPU, torch threads). The shipped files keep their
bytes (docs/design.md, "Checkpoint bytes")."""

from __future__ import annotations

import json
import shutil

import pytest
from safetensors import safe_open

from difftetris_cli import weights
from difftetris_cli.cli import main
from difftetris_cli.planning.checkpoints import (
    portable_path,
    reproducible_train,
    tensors_sha256,
)

TINY_NET = ["--epochs", "1", "--batch-size", "16", "--threads", "1", "--seed", "0"]
TINY_MASKGIT = [*TINY_NET, "--d-model", "16", "--layers", "1", "--heads", "2", "--ff", "32"]
TINY_DQN = ["--steps", "192", "--num-envs", "4", "--replay-size", "128", "--batch-size", "16",
            "--learning-starts", "32", "--target-sync", "10", "--metrics-interval", "64",
            "--max-steps", "30", "--conv-channels", "2", "--row-channels", "1",
            "--col-channels", "4", "--piece-emb", "2", "--hidden", "8"]


@pytest.fixture(scope="module")
def data8(tmp_path_factory):
    """Three short teacher episodes in windows of 8 (the shipped causal model's horizon,
    which ``--init v2`` needs), every episode kept."""
    folder = tmp_path_factory.mktemp("data8")
    main(["gen-data", "--episodes", "3", "--max-steps", "14", "--horizon", "8",
          "--top-pct", "100", "--out", str(folder / "d.npz"), "--db", str(folder / "r.db")])
    return folder / "d.npz"


def _train(tmp_path, name: str, argv: list[str], capsys) -> tuple[str, dict]:
    out = tmp_path / name / "ckpt.safetensors"  # each run in its own folder and registry
    out.parent.mkdir()
    main([*argv, "--out", str(out), "--db", str(out.parent / "runs.db")])
    summary = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert summary["sha256"] == weights.file_sha256(out)
    with safe_open(str(out), framework="pt") as f:
        meta = f.metadata()
    return summary["sha256"], meta


TRAININGS = {
    "denoiser": lambda d, d8: ["train-denoiser", "--arch", "maskgit", "--data", d,
                               *TINY_MASKGIT],
    "denoiser-tetris": lambda d, d8: ["train-denoiser", "--arch", "causal", "--init", "v2",
                                      "--data", d8, "--warmup-steps", "2", *TINY_NET],
    "dqn": lambda d, d8: ["train-dqn", *TINY_DQN],
    "dqn-points": lambda d, d8: ["train-dqn", "--reward", "points", "--gamma", "0.97",
                                 "--demos", d, "--demo-fraction", "0.25", *TINY_DQN],
}


@pytest.mark.parametrize("make_target", list(TRAININGS))
def test_same_command_twice_writes_the_same_bytes(make_target, tmp_path, capsys, dataset,
                                                  data8, one_thread):
    argv = TRAININGS[make_target](str(dataset), str(data8))
    first, meta = _train(tmp_path, "a", argv, capsys)
    second, _ = _train(tmp_path, "b", argv, capsys)
    assert first == second
    train = json.loads(meta["train"])
    text = meta["train"]
    assert "seconds" not in text and "run_id" not in train and "out" not in train
    assert str(tmp_path) not in text and "/tmp" not in json.dumps(meta)
    inputs = {"denoiser": {"data": dataset}, "denoiser-tetris": {"data": data8},
              "dqn": {}, "dqn-points": {"demos": dataset}}[make_target]
    for key, file in inputs.items():  # the datasets lie outside the working directory
        assert train[key] == f"sha256:{weights.file_sha256(file)}"
    side = json.loads((tmp_path / "a" / "ckpt.json").read_text())
    assert side["sha256"] == first and side["run_id"].startswith("train-")
    assert side["tensors_sha256"] == tensors_sha256(tmp_path / "a" / "ckpt.safetensors")
    assert side["machine"]["cpu"] and side["machine"]["torch_threads"] == 1
    if make_target.startswith("denoiser"):  # the timings stay in the sidecar
        assert all("seconds" in row for row in side["history"]) and "seconds" in side
        assert side["data"] == str(inputs["data"])  # the sidecar keeps the path as typed
        assert train["init"] == ("v2" if make_target == "denoiser-tetris" else None)
    else:
        assert "seconds" in side["metrics"]


def test_a_path_inside_the_working_directory_is_stored_relative(tmp_path, capsys, dataset,
                                                                monkeypatch, one_thread):
    """Typed relative or absolute, a dataset under the working directory is stored as its
    relative path: the same bytes either way (the Makefile's relative form)."""
    (tmp_path / "data").mkdir()
    shutil.copy(dataset, tmp_path / "data" / "d.npz")
    monkeypatch.chdir(tmp_path)
    digests = []
    for name, typed in (("rel", "data/d.npz"), ("abs", str(tmp_path / "data" / "d.npz")),
                        ("dot", "./data/../data/d.npz")):
        digest, meta = _train(tmp_path, name, ["train-denoiser", "--data", typed,
                                               *TINY_MASKGIT], capsys)
        digests.append(digest)
        assert json.loads(meta["train"])["data"] == "data/d.npz"
    assert len(set(digests)) == 1


def test_reproducible_train_drops_what_varies_between_runs(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    (tmp_path / "x.npz").write_bytes(b"abc")
    train = {"data": str(tmp_path / "x.npz"), "init": "v2", "out": "/somewhere/c.safetensors",
             "run_id": "train-denoiser-1", "seconds": 12.5, "epochs": 2,
             "history": [{"epoch": 1, "train_loss": 1.5, "seconds": 3.0,
                          "wall_seconds": 1.0}], "demos": None}
    assert reproducible_train(train) == {"data": "x.npz", "init": "v2", "epochs": 2,
                                         "history": [{"epoch": 1, "train_loss": 1.5}],
                                         "demos": None}
    assert train["seconds"] == 12.5  # the caller's dict is left alone
    outside = tmp_path.parent / f"{tmp_path.name}-outside.npz"
    outside.write_bytes(b"abc")
    try:
        assert portable_path(str(outside)) == f"sha256:{weights.file_sha256(outside)}"
    finally:
        outside.unlink()
    assert portable_path(None) is None and portable_path("v1") == "v1"


def test_tensors_digest_ignores_the_header(tmp_path):
    """The digest that compares a retraining with a shipped file whose header differs."""
    from difftetris_cli.planning.maskgit.model import load_denoiser, save_denoiser

    shipped = weights.DENOISERS["v1"]
    copy = tmp_path / "v1.safetensors"
    save_denoiser(load_denoiser(shipped)[0], copy, {"epochs": 10}, None)
    assert weights.file_sha256(copy) != weights.file_sha256(shipped)
    assert tensors_sha256(copy) == tensors_sha256(shipped)


@pytest.mark.parametrize("name, path", [*weights.DENOISERS.items(), *weights.CRITICS.items()])
def test_shipped_checkpoints_keep_their_recorded_bytes(name, path):
    """Every stored run, config hash and table row names a shipped checkpoint by its file
    sha256; rewriting one (even to strip its timings) would orphan them."""
    side = json.loads(path.with_suffix(".json").read_text())
    assert weights.file_sha256(path) == side["sha256"]
    assert tensors_sha256(path) == side["tensors_sha256"]
