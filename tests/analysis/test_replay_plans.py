"""The replay page's chosen plans (``decisions.plan``): the data the ghosts are drawn from.

Real episodes of every planner are recorded at small sizes; the page's plan data are
decoded with plain numpy and checked against the registry's rows: step 0 of each plan is
the played placement on the recorded board, each next imagined board is the previous one
with the imagined piece locked and full rows cleared (by hand, ``lock_and_clear``), and
the parting step is the first where the plan's piece or action is not what was played.
"""

from __future__ import annotations

import base64
import json

import numpy as np
import pytest
from analysis.test_replay import bits, lock_and_clear, page_data, rows, synthetic_episode
from helpers import run_cli, run_ids

from difftetris_cli.analysis import replay as RP
from difftetris_cli.cli import main
from difftetris_cli.planning.base import Plan

STEPS = 25
PLANNERS = {
    "maskgit": ["--denoiser", "v1", "--K", "8", "--H", "4"],
    "causal": ["--denoiser", "v2", "--K", "8", "--H", "4"],
    "expert": ["--planner", "expert", "--expert-eval", "heuristic"],
    "dqn": ["--planner", "dqn"],
}


def record_plans(db) -> dict[str, str]:
    """One recorded episode per planner in ``db``: {planner: run id}."""
    base = ["eval", "--episodes", "1", "--max-steps", str(STEPS), "--seed", "3", "--db", str(db)]
    for name, extra in PLANNERS.items():
        main(base + extra + ["--label", name])
    return dict(zip(PLANNERS, run_ids(db), strict=True))


@pytest.fixture(scope="module")
def recorded(tmp_path_factory):
    db = tmp_path_factory.mktemp("replay-plans") / "runs.db"
    return db, record_plans(db)


def decode_plans(data: dict) -> dict:
    P = data["plans"]
    n, L = data["n"], P["plan_len"]

    def arr(key, dtype, *shape):
        return np.frombuffer(base64.b64decode(P[key]), dtype=dtype).reshape(n, L, *shape)

    return {"L": L, "actions": arr("plan_actions", "i1"), "pieces": arr("plan_pieces", "i1"),
            "boards": arr("plan_boards", "u1", 25), "cells": arr("plan_cells", "u1", 4),
            "part": P["plan_part"]}


@pytest.mark.parametrize("name", list(PLANNERS))
def test_the_page_carries_each_planners_plan(recorded, tmp_path, capsys, name):
    db, ids = recorded
    out = tmp_path / f"{name}.html"
    code, _, err = run_cli(["show", ids[name], "--episode", "0", "--html", out, "--db", db],
                           capsys)
    assert code == 0, err
    data = page_data(out)
    decs = rows(db, ids[name])
    plans = decode_plans(data)
    assert plans["L"] == {"expert": 2, "dqn": 1}.get(name, 4)
    played = np.frombuffer(base64.b64decode(data["played"]), "u1").reshape(data["n"], 4)
    for i, d in enumerate(decs):
        plan = Plan.from_json(d["plan"])
        h_len = len(plan.actions)
        assert list(plans["actions"][i, :h_len]) == list(plan.actions)
        assert list(plans["pieces"][i, :h_len]) == list(plan.pieces)
        # step 0 is the real board and the played placement on it
        assert bytes(plans["boards"][i, 0]) == bytes(d["board"])[:25]
        assert set(plans["cells"][i, 0]) == set(played[i])
        # each next imagined board: the imagined piece locked, full rows cleared
        for h in range(1, h_len):
            if plan.actions[h - 1] < 0:
                break
            before = set(bits(bytes(plans["boards"][i, h - 1])))
            piece = {int(c) for c in plans["cells"][i, h - 1] if c != RP.NO_CELL}
            assert len(piece) == 4
            assert set(bits(bytes(plans["boards"][i, h]))) == lock_and_clear(before, piece)
        # where the imagined and the real future part
        part = next((h for h in range(h_len) if i + h >= len(decs)
                     or plan.pieces[h] != decs[i + h]["piece"]
                     or plan.actions[h] != decs[i + h]["action"]), h_len)
        assert plans["part"][i] == part >= 1  # step 0 is always what was played
        if name == "dqn":
            assert part == 1


def test_a_run_without_plans_has_none_and_a_mixed_one_marks_them(recorded):
    db, ids = recorded
    decs = [dict(r) for r in rows(db, ids["causal"])]
    run = {"run_id": ids["causal"], "label": "x", "config": "{}"}
    assert RP.replay_payload(run, None, [{**d, "plan": None} for d in decs])["plans"] is None
    no_key = [{k: v for k, v in d.items() if k != "plan"} for d in decs]  # an old registry
    assert RP.replay_payload(run, None, no_key)["plans"] is None
    mixed = [{**d, "plan": None} if i % 2 else d for i, d in enumerate(decs)]
    part = RP.replay_payload(run, None, mixed)["plans"]["plan_part"]
    assert all((p == -1) == (i % 2 == 1) for i, p in enumerate(part))


def test_a_full_episode_with_plans_stays_a_few_mb():
    """2000 decisions at K=64 with critic values and H=8 plans."""
    decs = synthetic_episode(2000, 64)
    rng = np.random.default_rng(0)
    for d in decs:
        pieces = [d["piece"], d["next_piece"], *rng.integers(7, size=6).tolist()]
        d["plan"] = Plan((d["action"], *rng.integers(40, size=7).tolist()),
                         tuple(int(p) for p in pieces)).to_json()
    run = {"run_id": "eval-x", "label": "big", "config": json.dumps({"K": 64, "H": 8})}
    html = RP.render_page(RP.replay_payload(run, None, decs))
    assert len(html.encode()) < 3.0e6
