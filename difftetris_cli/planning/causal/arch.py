"""The ``causal`` architecture's record: the piece-aware causal plan model (shipped as ``v2``).

A causal Transformer over the plan's placements that sees the piece of every position and
decodes with a key/value cache: K distinct prefixes over the known pieces by stochastic
beam search, each continued greedily under M imagined futures, scored in expectation.
Its own options: the number of imagined futures, the MPC discount and how the imagined
tail enters a candidate's value. Nothing here imports torch.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

from ...errors import check_choice, check_float, check_int
from ..base import Architecture
from .spec import (
    ARCH_NAME,
    CHECKPOINT_FORMAT,
    DEFAULT_FUTURES,
    DEFAULT_GAMMA,
    DEFAULT_TAIL,
    MAX_FUTURES,
    RERANKS,
    TAILS,
    VALUE_RERANKS,
)

PRECISIONS = ("fp32", "bf16")
"""The causal model's decode precisions (``--precision``)."""


@dataclass
class CausalOptions:
    """The planner options only ``causal`` uses."""

    futures: int = DEFAULT_FUTURES
    """Imagined futures each candidate is scored under (its expectation)."""
    gamma: float = DEFAULT_GAMMA
    """``--rerank mpc``: the discount of the plan's rewards and the leaf value."""
    tail: str = DEFAULT_TAIL
    """How the imagined tail enters a candidate's value (``TAILS``)."""
    precision: str = "fp32"
    """Arithmetic of the model's decode steps (``PRECISIONS``): fp32, the reference, or bf16
    (the parameters and the KV cache in bfloat16; its decisions differ from fp32's)."""
    compile: bool = False
    """Run each layer's one-token decode step through ``torch.compile`` (``model.CompiledStep``:
    its own decisions, as bf16's; eager fp32 is the reference)."""

    def validate(self) -> None:
        check_int("futures", self.futures, 1, MAX_FUTURES)
        check_float("gamma", self.gamma, 0.0, 1.0)
        check_choice("tail", self.tail, TAILS)
        check_choice("precision", self.precision, PRECISIONS)


def _load(path: str) -> Any:
    from .model import load_plan_model_v2

    return load_plan_model_v2(path)


def _save(model: Any, path: str, train: dict[str, Any], dataset_sha256: str | None) -> None:
    from .model import save_plan_model_v2

    save_plan_model_v2(model, path, train, dataset_sha256)


def _build(model: Any, shared: dict[str, Any], options: CausalOptions, critic: Any = None,
           oracle_pieces: bool = False, value: Any = None) -> Any:
    from .model import inference_copy
    from .planner import PlannerV2

    model = inference_copy(model, options.precision, options.compile)
    return PlannerV2(model, oracle_pieces=oracle_pieces, critic=critic,
                     futures=options.futures, gamma=options.gamma, tail=options.tail,
                     value=value, **shared)


def _train(*args: Any, **kwargs: Any) -> Any:
    from .training import train

    return train(*args, **kwargs)


def _check_data(arrays: dict, meta: dict, path: str) -> None:
    from .training import check_data

    check_data(arrays, meta, path)


def _model_config() -> type:
    from .model import PlanModelV2Config

    return PlanModelV2Config


CAUSAL = Architecture(
    name=ARCH_NAME, summary="a piece-aware causal plan model with a key/value cache "
                           "(beam-searched prefixes, greedy tails over imagined futures)",
    shipped="v2", checkpoint_format=CHECKPOINT_FORMAT, model_config=_model_config,
    options=CausalOptions, reranks=RERANKS, capabilities=frozenset(),
    load=_load, save=_save, build_planner=_build, train=_train,
    check_data=_check_data, value_reranks=VALUE_RERANKS)
