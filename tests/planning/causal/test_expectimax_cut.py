"""v2's expectimax tail continues the teacher's best ``expectimax_plans`` prefixes, however
many candidates K the sampler drew: on the hand-built scene of ``test_choice_rules`` (K = 3,
two live prefixes) with the teacher's cut set to 1, only the better live prefix is
continued over the third piece, and the other ranks below it."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from difftetris_cli.game import expert as X
from difftetris_cli.game.score import expectimax_values, plan_values
from difftetris_cli.planning.causal import planner as causal_planner

from .test_choice_rules import FUTURES, PENALTY, I, O, model, planner, scene  # noqa: F401


def test_the_expectimax_tail_cuts_at_the_teachers_n_not_at_k(model, monkeypatch):  # noqa: F811
    cut = 1
    params = replace(X.tetris_params(), expectimax_plans=cut)
    monkeypatch.setattr(causal_planner, "tetris_params", lambda: params)
    state, plans = scene()
    p = planner(model, "score", tail="expectimax")
    assert p.K == 3 > cut
    rollout, _ = p._score(state, plans, FUTURES)
    known = np.array([I, O])
    prefix = plans.actions[:, :2]
    want = expectimax_values(state.rows, prefix, known, plans.prefix_dead, PENALTY, cut, params)
    every = expectimax_values(state.rows, prefix, known, plans.prefix_dead, PENALTY, 3, params)
    tail_death = (plans.leaf_dead & ~plans.prefix_dead[:, None]).mean(axis=1)
    cost = params.death + PENALTY
    assert rollout.tolist() == pytest.approx((want - cost * tail_death).tolist(), abs=1e-9)
    # the cut matters here: a cut at K continues both live prefixes
    assert not np.allclose(want, every)
    # the better live prefix by two-placement value is the one continued
    two = plan_values(state.rows, prefix, known, plans.prefix_dead, PENALTY, params)
    live = np.flatnonzero(~plans.prefix_dead)
    best = live[np.argmax(two[live])]
    other = live[live != best]
    assert len(live) == 2 and (want[other] < want[best]).all()
