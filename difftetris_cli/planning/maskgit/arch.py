"""The ``maskgit`` architecture's record: the paper's PlanDenoiser (shipped as ``v1``).

A MaskGIT denoiser over the whole plan (DESIGN §4), sampled autoregressively under the
feasibility mask or by MaskGIT decoding (§5) and reranked by the heuristic, the critic or
both (§6). Its own options: the MaskGIT steps ``S`` and the fast modes of its passes
(``precision``, ``compile``). Nothing here imports torch: the loaders and the planner
are imported when called.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

from ...errors import check_choice, check_int
from ..base import Architecture
from .spec import CHECKPOINT_FORMAT, PRECISIONS, RERANKS


@dataclass
class MaskGITOptions:
    """The planner options only ``maskgit`` uses."""

    S: int = 8
    """MaskGIT decoding steps (``--constraint none``)."""
    precision: str = "fp32"
    """Precision of the denoiser's passes (``PRECISIONS``)."""
    compile: bool = False
    """Compile the passes with ``torch.compile`` before the first decision."""

    def validate(self) -> None:
        check_int("S", self.S, 1, 64)
        check_choice("precision", self.precision, PRECISIONS)


def _load(path: str) -> Any:
    from .model import load_denoiser

    return load_denoiser(path)[0].eval()


def _save(model: Any, path: str, train: dict[str, Any], dataset_sha256: str | None) -> None:
    from .model import save_denoiser

    save_denoiser(model, path, train, dataset_sha256)


def _build(model: Any, shared: dict[str, Any], options: MaskGITOptions, critic: Any = None,
           oracle_pieces: bool = False) -> Any:
    from .planner import DiffusionPlanner

    return DiffusionPlanner(model, oracle_pieces=oracle_pieces, critic=critic, S=options.S,
                            precision=options.precision, compile=options.compile, **shared)


def _train(*args: Any, **kwargs: Any) -> Any:
    from .training import train

    return train(*args, **kwargs)


def _check_data(arrays: dict, meta: dict, path: str) -> None:
    from .training import check_data

    check_data(arrays, meta, path)


def _model_config() -> type:
    from .model import DenoiserConfig

    return DenoiserConfig


MASKGIT = Architecture(
    name="maskgit", summary="the paper's MaskGIT plan denoiser (bidirectional, iterative "
                            "decoding or masked autoregressive sampling)",
    shipped="v1", checkpoint_format=CHECKPOINT_FORMAT, model_config=_model_config,
    options=MaskGITOptions, reranks=RERANKS, capabilities=frozenset({"sequential_reference"}),
    load=_load, save=_save, build_planner=_build, train=_train,
    check_data=_check_data)
