"""Fixtures of the evaluation tests (the local backend's reliability, Ray's)."""

from __future__ import annotations

from pathlib import Path

import pytest
from helpers import tiny_denoiser


@pytest.fixture(scope="module")
def ckpt(tmp_path_factory) -> Path:
    """A tiny untrained maskgit checkpoint (horizon 4), one per test module."""
    return tiny_denoiser(tmp_path_factory.mktemp("ckpt") / "tiny.safetensors")
