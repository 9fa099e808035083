"""Which torch device the networks run on (``--device``), and the moves to and from it.

``cpu`` is the default and the reference: fp32 on the CPU gives the same float bits on
every machine and thread count this project measured, hence the same decisions.
``cuda`` and ``mps`` run other kernels (other summation orders, TF32 or fused
attention), so their float results, and then possibly their decisions, differ from the
CPU's (docs/device.md). ``auto`` picks cuda, else mps, else cpu.

The planners stay device-agnostic: each network wrapper (``DenoiserRunner``,
``PlanModelV2.start``/``step``, ``DQNCritic``) moves its inputs to the device of its
parameters and hands back CPU arrays; checkpoints are always written from CPU tensors.
"""

from __future__ import annotations

import torch
from torch import nn

from ..errors import OptionError, check_choice

DEVICES = ("cpu", "cuda", "mps", "auto")
"""``--device``: the CPU (the reference), an NVIDIA GPU, Apple's GPU, or the first of
cuda, mps, cpu that this machine has."""
DEFAULT_DEVICE = "cpu"


def _cuda_problem() -> str | None:
    """Why ``cuda`` cannot be used here, or None when it can."""
    if torch.version.cuda is None:
        return f"this torch build ({torch.__version__}) has no CUDA support"
    if not torch.cuda.is_available():
        return f"this torch build ({torch.__version__}) sees no CUDA device"
    return None


def _mps_problem() -> str | None:
    """Why ``mps`` cannot be used here, or None when it can."""
    mps = getattr(torch.backends, "mps", None)
    if mps is None or not mps.is_built():
        return f"this torch build ({torch.__version__}) has no MPS support (Apple silicon only)"
    if not mps.is_available():
        return f"this torch build ({torch.__version__}) sees no MPS device"
    return None


def resolve_device(name: str, field: str = "device") -> torch.device:
    """The ``torch.device`` of a ``--device`` choice, or a one-line ``OptionError`` when
    it is not one of ``DEVICES`` or this machine does not have it (e.g. ``--device cuda:
    this torch build (2.13.0+cpu) has no CUDA support``)."""
    check_choice(field, name, DEVICES)
    if name == "auto":
        if _cuda_problem() is None:
            return torch.device("cuda")
        if _mps_problem() is None:
            return torch.device("mps")
        return torch.device("cpu")
    problem = {"cuda": _cuda_problem, "mps": _mps_problem}.get(name, lambda: None)()
    if problem is not None:
        raise OptionError(field, f"{name}: {problem}")
    return torch.device(name)


def module_device(module: nn.Module) -> torch.device:
    """The device of a network's parameters (CPU for a network without any)."""
    for p in module.parameters():
        return p.device
    return torch.device("cpu")


def synchronize(device: torch.device) -> None:
    """Wait for the device's queued kernels (a no-op on the CPU), for honest timings."""
    if device.type == "cuda":
        torch.cuda.synchronize(device)
    elif device.type == "mps":
        torch.mps.synchronize()


__all__ = ["DEFAULT_DEVICE", "DEVICES", "module_device", "resolve_device", "synchronize"]
