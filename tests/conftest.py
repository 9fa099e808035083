"""Fixtures shared by several test files."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch


@pytest.fixture
def one_thread():
    """Tiny ops on a loaded machine: one torch thread avoids thread hand-off stalls."""
    old = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(old)


@pytest.fixture(scope="session")
def dataset(tmp_path_factory) -> Path:
    """A teacher dataset of two short episodes (windows of 4, with the plan pieces the
    causal architecture needs), made once for the whole session."""
    folder = tmp_path_factory.mktemp("teacher-data")
    from difftetris_cli.cli import main

    main(["gen-data", "--episodes", "2", "--max-steps", "16", "--horizon", "4",
          "--out", str(folder / "d.npz"), "--db", str(folder / "r.db")])
    return folder / "d.npz"


def _maskgit(seed: int, peaked: bool = False, **cfg):
    from difftetris_cli.planning.maskgit.model import DenoiserConfig, PlanDenoiser

    torch.manual_seed(seed)
    model = PlanDenoiser(DenoiserConfig(**cfg)).eval()
    if peaked:  # candidates then share prefixes, as a trained model's do
        with torch.no_grad():
            model.rot_head.weight.mul_(8.0)
            model.x_head.weight.mul_(8.0)
    return model


@pytest.fixture(scope="session")
def maskgit_model():
    """An untrained maskgit denoiser of the paper's size at horizon 8 (seed 0)."""
    return _maskgit(0, horizon=8)


@pytest.fixture(scope="session")
def tiny_maskgit():
    """A tiny untrained maskgit denoiser (horizon 4, d 32, one layer; seed 3)."""
    return _maskgit(3, horizon=4, d_model=32, n_layers=1, n_heads=2, d_ff=64)


@pytest.fixture(scope="session")
def peaked_maskgit():
    """A small maskgit denoiser with sharpened heads (horizon 6; seed 0), so that sampled
    candidates share prefixes as a trained model's do."""
    return _maskgit(0, peaked=True, horizon=6, d_model=32, n_layers=2, n_heads=2, d_ff=64,
                    conv_channels=4)
