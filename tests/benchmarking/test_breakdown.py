"""The causal planner's breakdown adds up, and the floor counts the passes it ran.

Behaviour only: the parts are a split of the decision (an identity of the accounting),
the FLOPs follow from the shapes; no timing threshold anywhere.
"""

from __future__ import annotations

import json
import time

import pytest
import torch
from helpers import run_cli

from difftetris_cli.benchmarking import bench as B
from difftetris_cli.benchmarking import floor as F
from difftetris_cli.planning.causal.model import (
    PlanModelV2,
    PlanModelV2Config,
    save_plan_model_v2,
)
from difftetris_cli.planning.causal.planner import PlannerV2
from difftetris_cli.planning.timing import NO_TIMER, StageTimer

SMALL = PlanModelV2Config(horizon=4, d_model=32, n_layers=1, n_heads=2, d_ff=64,
                          conv_channels=8)
pytestmark = pytest.mark.usefixtures("one_thread")


@pytest.fixture(scope="module")
def causal_path(tmp_path_factory) -> str:
    torch.manual_seed(0)
    path = tmp_path_factory.mktemp("causal") / "tiny_v2.safetensors"
    save_plan_model_v2(PlanModelV2(SMALL).eval(), path, {}, None)
    return str(path)


def test_parts_keep_their_self_time():
    """A part inside a part is taken out of the outer one; stages are unchanged."""
    t = StageTimer()
    with t.part("outer"):
        time.sleep(0.002)
        with t.part("inner"):
            time.sleep(0.004)
    t.count("rows_3", 5)
    t.count("rows_3", 2)
    assert 0 < t.stages["outer"] < t.stages["inner"]
    assert t.counts == {"rows_3": 7}
    with NO_TIMER.part("x"):  # the default does nothing
        NO_TIMER.count("rows_1", 1)


def test_causal_bench_breakdown_adds_up(causal_path, capsys):
    code, out, err = run_cli(["bench", "--denoiser", causal_path, "--K", "8", "--H", "4",
                              "--decisions", "3", "--json"], capsys)
    assert code == 0, err
    rec = json.loads(out.strip().splitlines()[-1])
    assert rec["arch"] == "causal"
    parts = rec["breakdown"]
    assert tuple(parts) == B.PLANNER_PARTS
    assert all(v >= 0 for v in parts.values()), parts
    assert parts["decode"] > 0 and parts["engine"] > 0 and parts["tail"] > 0
    assert parts["expectimax"] == 0  # the heuristic rerank has no ply
    # the parts are a split of the instrumented decisions (rounding only)
    assert sum(parts.values()) == pytest.approx(rec["breakdown_ms"], abs=0.01)
    assert rec["breakdown_gap"] == pytest.approx(rec["breakdown_ms"] / rec["batched_mean_ms"]
                                                 - 1, abs=1e-3)
    assert set(rec["decode_steps_ms"]) == {"1", "2", "3", "4"}
    assert rec["rows_per_step"]["0"] == rec["rows_per_step"]["1"] == 1.0
    assert rec["floor_ms"] == rec["fp32_floor_ms"] > 0 and rec["bf16_floor_ms"] > 0
    assert rec["ms_per_floor"] == pytest.approx(rec["batched_ms"] / rec["floor_ms"], rel=0.01)
    assert rec["cpu_label"].startswith(rec["cpu"]) and "cpu_isa" in rec
    code, out, err = run_cli(["bench", "--denoiser", causal_path, "--K", "8", "--H", "4",
                              "--decisions", "2"], capsys)
    assert code == 0, err
    assert "decode" in out and "x floor" in out


def test_expectimax_is_its_own_part(causal_path):
    model = B.load_bench_denoiser(causal_path)[0]
    planner = PlannerV2(model, K=8, H=2, rerank="score", tail="expectimax")
    timer = StageTimer()
    planner.timer = timer
    states = B.realistic_states(2)
    planner.start_episode(0, 0)
    planner.plan(states[0])
    assert timer.stages["expectimax"] > 0 and "scoring" in timer.stages
    assert sum(v for k, v in timer.counts.items() if k.startswith("rows_")) > 2


def test_floor_flops_follow_the_shapes():
    model = PlanModelV2(SMALL)
    s = F.Shapes(model)
    d, f = SMALL.d_model, SMALL.d_ff
    assert s.per_token_blocks == 2 * (d * 3 * d + d * d + d * f + f * d)
    assert s.per_token_heads == 2 * d * 40
    c = SMALL.conv_channels
    conv = 2 * 200 * (c * 9 + c * c * 9)
    assert s.per_board == conv + 2 * (c * 50 + 2 * 16) * d
    assert s.causal_flops({0: 1, 1: 1}) == s.per_board + s.token_flops(1) + s.token_flops(2)
    assert s.token_flops(3) - s.token_flops(2) == 4 * d
    assert [F.bucket(x) for x in (0.5, 1, 3, 64, 65)] == [1, 1, 4, 64, 128]
    r = F.rates(s, [3, 60], precisions=("fp32",), seconds=0.005)
    assert set(r["fp32"]) == {4, 64} and all(v > 0 for v in r["fp32"].values())
    assert F.floor_ms([(60, 1e6)], r["fp32"]) == pytest.approx(1e9 / r["fp32"][64])
