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


# ---------------------------------------------------------------------------- --compile
def _has_cxx() -> bool:
    """A C++ compiler inductor can use (it reads $CXX, else looks for g++ / clang++)."""
    import os
    import shutil

    return any(shutil.which(c) for c in (os.environ.get("CXX", ""), "g++", "c++", "clang++")
               if c)


def _one_decision_each(fast, model, capsys):
    """One decision of a compiled planner and of the eager one on the same state, from the
    same episode seed: ``(state, compiled decision, eager decision, stderr meanwhile)``."""
    state = realistic_states(1)[0]
    planner, eager = PlannerV2(fast, K=8, H=4), PlannerV2(model, K=8, H=4)
    capsys.readouterr()
    for p in (planner, eager):
        p.start_episode(0, 0)
    d, e = planner.plan(state), eager.plan(state)
    return state, d, e, capsys.readouterr().err


def test_compile_is_a_copy_whose_steps_run_through_the_graph(capsys):
    """``inference_copy(..., compile=True)``: a new module over the same parameters whose
    one-token steps go through ``CompiledStep``; the planner traces them in ``prepare``
    (before its first decision, the random state put back), and the compiled logits stay
    those of eager fp32 within float rounding. Without a C++ compiler: one warning, and
    the steps run eager."""
    from difftetris_cli.planning.causal.model import CompiledStep, block_step

    torch.manual_seed(0)
    model = PlanModelV2(SMALL).eval()
    fast = inference_copy(model, "fp32", compile=True)
    assert fast is not model and isinstance(fast.block_step, CompiledStep)
    assert model.block_step is block_step  # the reference is left as it was
    assert fast.pos_emb is model.pos_emb  # shared, not copied
    state, d, e, err = _one_decision_each(fast, model, capsys)
    assert fast.block_step.warm
    from difftetris_cli.game import engine as T
    assert T.valid_mask_rows(state.rows, np.array([state.piece]))[0, d.action]
    if not _has_cxx():
        assert err.count("Warning:") == 1 and fast.block_step.failed
        return
    assert "Warning" not in err and "compiled the causal decode steps" in err, err
    assert not fast.block_step.failed
    np.testing.assert_allclose(d.rollout_scores, e.rollout_scores, rtol=1e-4, atol=1e-3)
    fut = np.array([[1, 2, 3, 4]])
    a, b = (sample_plans_v2(m, state.rows, state.piece, state.next_piece, 8, 4, 1.0,
                            np.random.default_rng(0), fut, keep_logits=True)
            for m in (model, fast))
    ok = np.isfinite(a.logits)
    np.testing.assert_allclose(b.logits[ok], a.logits[ok], rtol=1e-4, atol=1e-4)


def test_compile_failure_falls_back_to_eager_with_one_warning(capsys, monkeypatch):
    """A compiler error at a step's first call (no toolchain, a compiler bug): one warning
    on stderr, that step and every later one eager, and so the decisions of eager fp32,
    bit for bit."""
    from difftetris_cli.planning.causal import model as M

    def broken(*args):
        raise RuntimeError("InvalidCxxCompiler: No working C++ compiler found\nmore")

    torch.manual_seed(0)
    model = PlanModelV2(SMALL).eval()
    fast = inference_copy(model, "fp32", compile=True)
    monkeypatch.setattr(fast.block_step, "fn", broken)
    _, d, e, err = _one_decision_each(fast, model, capsys)
    assert err.count("Warning:") == 1 and "InvalidCxxCompiler" in err
    assert "more" not in err and fast.block_step.failed
    assert (d.action, d.chosen) == (e.action, e.chosen)
    assert d.rollout_scores.tobytes() == e.rollout_scores.tobytes()
    assert M.CompiledStep is type(fast.block_step)
