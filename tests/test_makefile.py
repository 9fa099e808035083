"""The Makefile's products are file targets with their real inputs: a checkpoint target
makes its dataset first when the dataset is missing (a fresh clone), and a product whose
inputs are older is up to date (``make -n`` prints what would run, runs nothing)."""

from __future__ import annotations

import os
import shutil
import subprocess

import pytest
from helpers import ROOT

pytestmark = pytest.mark.skipif(shutil.which("make") is None, reason="no make on this machine")


def dry_run(*args: str) -> str:
    out = subprocess.run(["make", "-n", "-C", str(ROOT), *args], capture_output=True,
                         text=True, timeout=60)
    assert out.returncode == 0, out.stderr
    return out.stdout


@pytest.mark.parametrize("target,data_var,arch", [("denoiser", "DATA", "maskgit"),
                                                  ("denoiser-v2", "DATA_V2", "causal")])
def test_a_checkpoint_without_its_dataset_makes_the_dataset_first(tmp_path, target, data_var,
                                                                   arch):
    data = tmp_path / "fresh" / "teacher.npz"
    plan = dry_run(target, f"{data_var}={data}", f"PIPEDB={tmp_path / 'p.db'}")
    gen, train = plan.find("gen-data"), plan.find("train-denoiser")
    assert 0 <= gen < train, plan
    assert f"--out {data}" in plan and f"--data {data}" in plan and f"--arch {arch}" in plan


def test_a_checkpoint_newer_than_its_dataset_is_up_to_date(tmp_path):
    data = tmp_path / "teacher.npz"
    data.write_bytes(b"x")
    os.utime(data, (0, 0))  # older than any checkout
    plan = dry_run("denoiser", f"DATA={data}")
    assert "train-denoiser" not in plan and "gen-data" not in plan


def test_a_newer_dataset_retrains(tmp_path):
    data = tmp_path / "teacher.npz"
    data.write_bytes(b"x")  # now: newer than the shipped checkpoint
    plan = dry_run("denoiser", f"DATA={data}")
    assert "train-denoiser" in plan and "gen-data" not in plan
