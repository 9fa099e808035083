"""bf16 decoding of the causal model: its own arithmetic, fp32 untouched."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from difftetris_cli.benchmarking.bench import realistic_states
from difftetris_cli.errors import OptionError
from difftetris_cli.planning.causal.arch import CausalOptions
from difftetris_cli.planning.causal.model import PlanModelV2, PlanModelV2Config, inference_copy
from difftetris_cli.planning.causal.planner import PlannerV2
from difftetris_cli.planning.causal.sampler import sample_plans_v2

SMALL = PlanModelV2Config(horizon=4, d_model=32, n_layers=1, n_heads=2, d_ff=64,
                          conv_channels=8)


@pytest.fixture(autouse=True)
def _one_thread(one_thread):
    """Tiny ops on a shared machine: one torch thread."""


def test_fp32_is_the_model_itself_and_bf16_a_copy():
    torch.manual_seed(0)
    model = PlanModelV2(SMALL).eval()
    assert inference_copy(model, "fp32") is model
    half = inference_copy(model, "bf16")
    assert half is not model and half.pos_emb.dtype == torch.bfloat16
    assert model.pos_emb.dtype == torch.float32  # the original is left as it was
    with pytest.raises(ValueError):
        inference_copy(model, "fp16")
    with pytest.raises(OptionError):
        CausalOptions(precision="int8").validate()


def test_bf16_plans_are_feasible_and_close_to_fp32():
    torch.manual_seed(0)
    model = PlanModelV2(SMALL).eval()
    half = inference_copy(model, "bf16")
    state = realistic_states(1)[0]
    fut = np.array([[1, 2, 3, 4]])
    a = sample_plans_v2(model, state.rows, state.piece, state.next_piece, 8, 4, 1.0,
                        np.random.default_rng(0), fut, keep_logits=True)
    b = sample_plans_v2(half, state.rows, state.piece, state.next_piece, 8, 4, 1.0,
                        np.random.default_rng(0), fut, keep_logits=True)
    assert b.logits.dtype == np.float32
    ok = np.isfinite(a.logits) & np.isfinite(b.logits)
    np.testing.assert_allclose(b.logits[ok], a.logits[ok], atol=0.1)  # bf16 rounding only
    planner = PlannerV2(half, K=8, H=4)
    planner.start_episode(0, 0)
    d = planner.plan(state)
    from difftetris_cli.game import engine as T
    assert T.valid_mask_rows(state.rows, np.array([state.piece]))[0, d.action]
