"""The seed-salt table: values pinned (they are part of every recorded result), each salt
distinct, and the streams that use them draw from the salted generator."""

from __future__ import annotations

import numpy as np

from difftetris_cli.game import engine as T
from difftetris_cli.game import seeds
from difftetris_cli.planning.causal.model import PlanModelV2, PlanModelV2Config
from difftetris_cli.planning.causal.planner import PlannerV2
from difftetris_cli.planning.maskgit.planner import DiffusionPlanner

PINNED = {
    "PIECES": 0x7E7, "MASKGIT_PLANNER": 1, "CAUSAL_PLANNER": 2, "SEQUENTIAL_REFERENCE": 0x5E9,
    "REALISTIC_STATES": 0xBE7C, "BENCH_TOKENS": 0xF10, "DENOISER_SPLIT": 17,
    "DQN_TRAINING": 0xD0, "TEACHER_TUNING": 0xCE7, "VALUE_SPLIT": 0x7A1, "SEARCH_FUTURES": 3,
}


def test_salt_values_are_pinned_and_distinct():
    assert seeds.SALTS == PINNED
    assert all(getattr(seeds, name) == value for name, value in PINNED.items())
    assert len(set(seeds.SALTS.values())) == len(seeds.SALTS)


def _same_stream(a: np.random.Generator, b: np.random.Generator) -> bool:
    return a.integers(0, 2**31, size=32).tolist() == b.integers(0, 2**31, size=32).tolist()


def test_the_game_and_the_planners_draw_from_their_salted_streams(tiny_maskgit):
    assert _same_stream(T.episode_rng(5, 3), np.random.default_rng([5, 3, seeds.PIECES]))
    maskgit = DiffusionPlanner(tiny_maskgit, H=4)
    maskgit.start_episode(5, 3)
    assert _same_stream(maskgit.rng, np.random.default_rng([5, 3, seeds.MASKGIT_PLANNER]))
    v2 = PlannerV2(PlanModelV2(PlanModelV2Config(horizon=4, d_model=32, n_layers=1,
                                                 n_heads=2, d_ff=32)), H=4)
    v2.start_episode(5, 3)
    assert _same_stream(v2.rng, np.random.default_rng([5, 3, seeds.CAUSAL_PLANNER]))
    assert _same_stream(v2.search_rng, np.random.default_rng([5, 3, seeds.SEARCH_FUTURES]))
