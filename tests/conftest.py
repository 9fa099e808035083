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
