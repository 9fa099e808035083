"""A plan horizon H above the plan model's trained horizon is one ``OptionError`` on H,
from ``base.check_horizon``, whichever planner (or the bench) is asked."""

from __future__ import annotations

import pytest
import torch

from difftetris_cli.benchmarking.bench import BenchConfig, run_bench
from difftetris_cli.errors import OptionError
from difftetris_cli.planning.architectures import architecture
from difftetris_cli.planning.base import check_horizon
from difftetris_cli.planning.causal.model import PlanModelV2, PlanModelV2Config
from difftetris_cli.planning.causal.planner import PlannerV2
from difftetris_cli.planning.maskgit.planner import DiffusionPlanner

MESSAGE = "H 5 exceeds the denoiser's trained horizon 4; use at most 4"


def _refused(call) -> OptionError:
    with pytest.raises(OptionError) as info:
        call()
    assert info.value.field == "H" and str(info.value) == MESSAGE
    return info.value


def test_check_horizon_bounds():
    check_horizon(4, 4)
    check_horizon(1, 4)
    err = _refused(lambda: check_horizon(5, 4))
    assert err.as_flag().startswith("--H 5 exceeds")


def test_both_planners_refuse_h_above_the_trained_horizon(tiny_maskgit):
    torch.manual_seed(0)
    v2 = PlanModelV2(PlanModelV2Config(horizon=4, d_model=32, n_layers=1, n_heads=2, d_ff=32))
    DiffusionPlanner(tiny_maskgit, H=4)
    PlannerV2(v2, H=4)
    _refused(lambda: DiffusionPlanner(tiny_maskgit, H=5))
    _refused(lambda: PlannerV2(v2, H=5))
    _refused(lambda: PlannerV2(v2, H=5, rerank="score", tail="expectimax"))


def test_the_rollout_tail_may_look_past_the_models_horizon():
    """With ``--tail teacher`` the model decodes the two known placements and the fixed
    policy plays the rest, so H is bounded by nothing the model has."""
    check_horizon(24, 4, "teacher")
    _refused(lambda: check_horizon(5, 4, "survival"))
    torch.manual_seed(0)
    v2 = PlanModelV2(PlanModelV2Config(horizon=4, d_model=32, n_layers=1, n_heads=2, d_ff=32))
    assert PlannerV2(v2, H=16, rerank="score", tail="teacher").H == 16
    with pytest.raises(OptionError, match="trained horizon 1"):
        check_horizon(3, 1, "teacher")


def test_maskgit_forward_refuses_more_tokens_than_the_trained_horizon(tiny_maskgit):
    tok = torch.zeros(1, 5, dtype=torch.long)
    _refused(lambda: tiny_maskgit(torch.zeros(1, 20, 10), torch.tensor([0]),
                                  torch.tensor([1]), tok, tok))


def test_bench_refuses_h_above_the_trained_horizon(tiny_maskgit):
    cfg = BenchConfig(K=4, H=5, decisions=1, sequential=False)
    _refused(lambda: run_bench(cfg, tiny_maskgit, states=[], progress=None,
                               arch=architecture("maskgit")))
