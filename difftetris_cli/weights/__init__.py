"""Shipped default checkpoints (trained by ``make denoiser dqn``) and their metadata."""

from __future__ import annotations

from pathlib import Path

HERE = Path(__file__).resolve().parent
DENOISER = HERE / "denoiser.safetensors"
DQN = HERE / "dqn.safetensors"


def default_denoiser_path() -> str:
    return str(DENOISER)


def default_dqn_path() -> str:
    return str(DQN)
