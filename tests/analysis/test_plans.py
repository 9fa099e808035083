"""``analysis.plans``: each recorded plan lined up with the decisions really played,
checked against a plain loop over the registry's rows and the per-cell rules."""

from __future__ import annotations

import json
import sqlite3

import numpy as np
import pandas as pd
import pytest
from helpers import run_cli
from reference import place, to_lists

from difftetris_cli.analysis.plans import plan_reality, plan_summary
from difftetris_cli.game import engine as T
from difftetris_cli.runs.registry import Registry


@pytest.fixture(scope="module")
def h4_run(tmp_path_factory):
    folder = tmp_path_factory.mktemp("plans")
    db = folder / "r.db"
    from difftetris_cli.cli import main

    try:
        main(["eval", "--denoiser", "tetris", "--K", "8", "--H", "4", "--episodes", "2",
              "--max-steps", "24", "--seed", "2", "--db", str(db), "--format", "json"])
    except SystemExit:
        pass
    run_id = sqlite3.connect(db).execute("SELECT run_id FROM runs").fetchone()[0]
    return db, run_id


def test_plans_line_up_with_what_was_played(h4_run):
    db, run_id = h4_run
    conn = sqlite3.connect(db)
    rows = conn.execute("SELECT episode, step, piece, action, board, points, plan FROM "
                        "decisions WHERE run_id = ? ORDER BY episode, step", (run_id,)).fetchall()
    with Registry(db, create=False) as registry:
        frame = plan_reality(registry, run_id)
    assert len(frame) == len(rows)
    by_key = {(r.episode, r.step): r for r in frame.itertuples()}
    for i, (ep, step, _piece, _action, board, _pts, plan) in enumerate(rows):
        p = json.loads(plan)
        later = [r for r in rows[i:] if r[0] == ep][:4]
        followed = 0
        for h, r in enumerate(later):
            if p["actions"][h] < 0 or p["pieces"][h] != r[2] or p["actions"][h] != r[3]:
                break
            followed += 1
        b, imagined, made = to_lists(T.unpack_board_bytes(board)), 0, 0
        for h in range(4):
            if p["actions"][h] < 0:
                break
            b, lines, over = place(b, p["pieces"][h], p["actions"][h])
            imagined += {0: 0, 1: 2, 2: 5, 3: 15, 4: 60}[lines]
            made += 1
            if over:
                break
        real = sum(r[5] for r in later[:made])
        got = by_key[(ep, step)]
        assert (got.followed, got.imagined_points, got.real_points) == (followed, imagined, real)
        assert got.optimism == imagined - real
    s = plan_summary(frame)
    assert s["decisions"] == len(rows) and 0 <= s["followed_to_end"] <= 1
    assert s["followed"] == pytest.approx(np.mean(frame["followed"]))
    assert s["followed"] >= 1  # the first placement of a plan is always the one played


def test_a_registry_without_plans_gives_an_empty_frame(tmp_path, capsys):
    db = tmp_path / "old.db"
    code, _, err = run_cli(["eval", "--planner", "expert", "--episodes", "1", "--max-steps", "5",
                            "--db", db], capsys)
    assert code == 0, err
    conn = sqlite3.connect(db)
    conn.execute("ALTER TABLE decisions DROP COLUMN plan")
    conn.commit()
    run_id = conn.execute("SELECT run_id FROM runs").fetchone()[0]
    with Registry(db, create=False) as registry:
        assert plan_reality(registry, run_id).empty
    assert plan_summary(pd.DataFrame()) == {}
