"""``difftetris bench``: it runs, prints every key, its reference is sound, bad input exits 2.

Speed itself is measured by the bench, never asserted here.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch
from helpers import ROOT, run_cli

from difftetris_cli.benchmarking import bench as B
from difftetris_cli.benchmarking.sequential import SequentialReference
from difftetris_cli.game import engine as T
from difftetris_cli.game.states import HEIGHT_BINS, max_height
from difftetris_cli.planning.maskgit import planner as D
from difftetris_cli.planning.maskgit.model import DenoiserConfig, PlanDenoiser, save_denoiser
from difftetris_cli.planning.timing import NO_TIMER, StageTimer
from difftetris_cli.runs import machine as MC

KEYS = {"K", "H", "constraint", "rerank", "batched_ms", "sequential_ms", "forward_ms",
        "speedup", "overhead", "breakdown", "decisions", "threads", "torch", "cpu_count"}
TINY = DenoiserConfig(horizon=4, d_model=16, n_layers=1, n_heads=2, d_ff=32, conv_channels=4)


pytestmark = pytest.mark.usefixtures("one_thread")


@pytest.fixture(scope="module")
def tiny_model() -> PlanDenoiser:
    torch.manual_seed(0)
    return PlanDenoiser(TINY).eval()


@pytest.fixture(scope="module")
def tiny_path(tmp_path_factory, tiny_model) -> str:
    path = tmp_path_factory.mktemp("bench") / "tiny.safetensors"
    save_denoiser(tiny_model, path, {}, None)
    return str(path)


def check_record(rec: dict, K: int, H: int, constraint: str, rerank: str) -> None:
    assert KEYS <= set(rec), KEYS - set(rec)
    assert (rec["K"], rec["H"], rec["constraint"], rec["rerank"]) == (K, H, constraint, rerank)
    assert set(rec["breakdown"]) == set(B.BREAKDOWN_KEYS)
    for key in ("batched_ms", "forward_ms", "overhead"):
        assert isinstance(rec[key], float) and rec[key] > 0, key
    assert all(v >= 0 for k, v in rec["breakdown"].items() if k != "bookkeeping")
    # the breakdown is a split of batched_ms (an identity of the accounting, not a timing)
    assert sum(rec["breakdown"].values()) == pytest.approx(rec["batched_ms"], abs=0.01)
    assert rec["torch"] == torch.__version__ and rec["cpu_count"] >= 1
    # the CPU told apart from others of its model name: family, model, vector extensions
    assert rec["cpu_label"].startswith(rec["cpu"]) and isinstance(rec["cpu_isa"], list)
    assert rec["torch_cpu_capability"] == torch.backends.cpu.get_cpu_capability()


def test_bench_json_has_every_key(tiny_path, capsys):
    code, out, err = run_cli(["bench", "--denoiser", tiny_path, "--K", "6", "--H", "3",
                              "--decisions", "2", "--sequential-decisions", "1", "--json"],
                             capsys)
    assert code == 0, err
    rec = json.loads(out.strip().splitlines()[-1])
    check_record(rec, 6, 3, "mask", "heuristic")
    assert rec["decisions"] == 2 and rec["threads"] == 1
    assert rec["sequential_ms"] > 0 and rec["speedup"] > 0
    # seeded: the same options give the same decisions (the digest a faster planner keeps)
    code, out, _ = run_cli(["bench", "--denoiser", tiny_path, "--K", "6", "--H", "3",
                            "--decisions", "2", "--no-sequential", "--json"], capsys)
    assert json.loads(out.strip().splitlines()[-1])["decisions_digest"] == rec["decisions_digest"]


def test_bench_grid_and_critic_rerank(tiny_path, capsys):
    """The grid is one JSON list; H above the horizon (4) is skipped with a note."""
    code, out, err = run_cli(["bench", "--denoiser", tiny_path, "--grid", "--decisions", "2",
                              "--no-sequential", "--constraint", "none", "--rerank", "hybrid",
                              "--json"], capsys)
    assert code == 0, err
    recs = json.loads(out.strip().splitlines()[-1])
    assert [(r["K"], r["H"]) for r in recs] == [(16, 4), (32, 4), (64, 4)]
    for r in recs:
        check_record(r, r["K"], 4, "none", "hybrid")
        assert r["sequential_ms"] is None and r["speedup"] is None
    assert "H=8" in err


def test_bench_table_output(tiny_path, capsys):
    code, out, err = run_cli(["bench", "--denoiser", tiny_path, "--K", "4", "--H", "2",
                              "--decisions", "1", "--no-sequential"], capsys)
    assert code == 0, err
    assert "batched" in out and "K=4 H=2" in out
    assert "CPU: " + MC.cpu_label() in " ".join(out.split())  # the caption names the CPU


def test_sequential_reference_only_feasible_actions(tiny_model):
    """Replay every candidate of the one-at-a-time reference: each action is feasible."""
    ref = SequentialReference(tiny_model, K=6, H=4)
    for i, state in enumerate(B.realistic_states(6)):
        ref.start_episode(0, i)
        pieces = np.concatenate([[state.piece, state.next_piece], [i % 7, (i + 3) % 7]])
        c = ref.sample_masked(state, pieces)
        for k in range(6):
            rows = state.rows.copy()
            for h in range(4):
                feas = T.valid_mask_rows(rows, pieces[h:h + 1])[0]
                if not feas.any():
                    assert c.dead[k]
                    break
                assert feas[c.actions[k, h]], (i, k, h)
                rows, _, over = T.place_rows(rows, pieces[h:h + 1], c.actions[k, h:h + 1])
                if over[0]:
                    assert c.dead[k]
                    break
            np.testing.assert_array_equal(rows[0], c.rows[k])
        d = ref.plan(state)
        assert T.valid_mask_rows(state.rows, np.array([state.piece]))[0, d.action]


def test_stage_timers_time_every_stage_and_leave_decisions_unchanged(tiny_model):
    """The breakdown reads the planner's own timers: same decisions with and without."""
    states = B.realistic_states(3)
    planner = D.DiffusionPlanner(tiny_model, K=8, H=4)
    plain = []
    for i, s in enumerate(states):
        planner.start_episode(0, i)
        plain.append(planner.plan(s).action)
    timer = StageTimer()
    planner.timer = timer
    timed = []
    for i, s in enumerate(states):
        planner.start_episode(0, i)
        timed.append(planner.plan(s).action)
    planner.timer = NO_TIMER
    assert timed == plain
    for stage in ("forward", "masks", "simulation", "scoring"):
        assert timer.stages[stage] > 0, stage
    assert timer.details["runner_logits"] > 0 and timer.details["sampling"] > 0
    before = dict(timer.stages)  # detached: a later decision adds nothing to it
    planner.start_episode(0, 0)
    planner.plan(states[0])
    assert timer.stages == before and planner.runner.timer is NO_TIMER


def test_realistic_states_are_deterministic_and_spread():
    a, b = B.realistic_states(6), B.realistic_states(6, seed=0)
    assert all((x.rows == y.rows).all() and x.piece == y.piece for x, y in zip(a, b, strict=True))
    heights = [max_height(s.rows) for s in a]
    for (lo, hi), h in zip(HEIGHT_BINS, heights[:3], strict=True):
        assert lo <= h <= hi


def test_estimate_table_hours():
    # 8 rows x 100 episodes x 2000 steps at 18 ms, 2 workers: 8 * 3600 s / 2 = 4 h
    assert B.estimate_table_hours([18.0] * 8) == pytest.approx(4.0)
    assert B.estimate_table_hours({"a": 36.0}, episodes=10, steps=100, workers=1) == \
        pytest.approx(36.0 * 1000 / 3.6e6)


@pytest.mark.parametrize("argv, needle", [
    (["--K", "0"], "--K"),
    (["--H", "0"], "--H"),
    (["--H", "5"], "horizon"),
    (["--constraint", "soft"], "--constraint"),
    (["--rerank", "oracle"], "--rerank"),
    (["--decisions", "-1"], "--decisions"),
])
def test_bench_bad_input_exits_2(tiny_path, capsys, argv, needle):
    code, out, err = run_cli(["bench", "--denoiser", tiny_path, *argv], capsys)
    assert code == 2
    assert err.startswith("Error:") and needle in err and len(err.strip().splitlines()) == 1


def test_sequential_reference_maskgit_runs(tiny_model):
    """Under --constraint none the reference may pick an infeasible action (the planner
    fails); it still returns one decision over K candidates."""
    ref = SequentialReference(tiny_model, K=4, H=3, S=4, constraint="none")
    ref.start_episode(0, 0)
    d = ref.plan(B.realistic_states(1)[0])
    assert d.rollout_scores.shape == (4,) and 0 <= d.chosen < 4


def _load_script(name: str):
    import importlib.util

    script = ROOT / "benchmarks" / f"{name}.py"
    spec = importlib.util.spec_from_file_location(name, script)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_gemm_floor_counts_the_models_matrix_products(capsys):
    floor = _load_script("gemm_floor")
    cfg = DenoiserConfig(horizon=8)
    model = PlanDenoiser(cfg)
    macs = sum(m.weight.numel() for blk in model.blocks
               for m in blk.modules() if isinstance(m, torch.nn.Linear))
    assert floor.matrix_flops(576, cfg) == 2 * 576 * macs
    floor.main(["--K", "4", "--H", "2", "--rows-per-pass", "3", "--seconds", "0.05"])
    rec = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert rec["matrix_gflop_per_decision"] == round(floor.matrix_flops(3 * 3 * 2, cfg) / 1e9, 3)
    assert rec["fp32_gflops"] > 0 and rec["bf16_floor_ms"] > 0


def test_records_name_checkpoints_without_machine_paths(tiny_path, capsys, tmp_path,
                                                        monkeypatch):
    """A shipped checkpoint is named by its name, another by its path relative to the
    working directory (where it lies below it); each with its sha256."""
    from difftetris_cli import weights

    code, out, err = run_cli(["bench", "--denoiser", "v2", "--K", "4", "--H", "2",
                              "--decisions", "1", "--json"], capsys)
    assert code == 0, err
    rec = json.loads(out.strip().splitlines()[-1])
    assert rec["denoiser"] == "v2" and rec["arch"] == "causal"
    assert rec["denoiser_sha256"] == weights.sha256(weights.DENOISERS["v2"])
    monkeypatch.chdir(Path(tiny_path).parent)
    code, out, err = run_cli(["bench", "--denoiser", tiny_path, "--K", "4", "--H", "2",
                              "--decisions", "1", "--no-sequential", "--json"], capsys)
    assert code == 0, err
    rec = json.loads(out.strip().splitlines()[-1])
    assert rec["denoiser"] == Path(tiny_path).name and rec["arch"] == "maskgit"


def test_committed_bench_records_hold_no_machine_paths():
    for path in sorted((ROOT / "docs" / "bench").glob("*.json")):
        text = path.read_text()
        assert '"/' not in text, f"{path.name} names an absolute path"
