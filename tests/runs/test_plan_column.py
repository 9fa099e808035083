"""``decisions.plan``: the chosen plan round-trips, and registries made before it still work.

A registry of the old schema is made by recording a run and dropping the column (SQLite
>= 3.35), which leaves exactly the table of the first schema. Readers (``report``,
``show``) read it as it is, without writing; a writer (a resumed run, a new one) adds the
column, after which old rows read NULL and new ones their plans.
"""

from __future__ import annotations

import json
import sqlite3

import pytest
from helpers import COMPARED, connect, emulate_crash, records, run_cli, run_ids

from difftetris_cli.planning.base import Plan
from difftetris_cli.runs.registry import DECISION_COLUMNS, Registry

pytestmark = pytest.mark.skipif(sqlite3.sqlite_version_info < (3, 35),
                                reason="ALTER TABLE DROP COLUMN needs SQLite 3.35")

EXPERT = ["eval", "--planner", "expert", "--expert-eval", "heuristic", "--episodes", "2",
          "--max-steps", "12", "--seed", "1"]


def columns(db) -> list[str]:
    conn = connect(db)
    try:
        return [r[1] for r in conn.execute("PRAGMA table_info(decisions)")]
    finally:
        conn.close()


def plans(db, run_id: str) -> list[tuple[int, int, str | None]]:
    conn = connect(db)
    try:
        return [tuple(r) for r in conn.execute(
            "SELECT episode, action, plan FROM decisions WHERE run_id = ? ORDER BY episode, step",
            [run_id])]
    finally:
        conn.close()


def make_old(db) -> None:
    conn = sqlite3.connect(str(db))
    with conn:
        conn.execute("ALTER TABLE decisions DROP COLUMN plan")
    conn.close()
    assert columns(db) == [c for c in DECISION_COLUMNS if c != "plan"]


def test_the_plan_column_round_trips(tmp_path, capsys):
    db = tmp_path / "runs.db"
    assert run_cli(EXPERT + ["--db", db, "--label", "x"], capsys)[0] == 0
    assert columns(db) == list(DECISION_COLUMNS)
    (run_id,) = run_ids(db)
    rows = plans(db, run_id)
    assert len(rows) == 24
    for _, action, text in rows:
        plan = Plan.from_json(text)
        assert plan is not None and plan.to_json() == text and plan.actions[0] == action
        assert set(json.loads(text)) == {"actions", "pieces"}


def test_an_old_registry_is_read_resumed_and_appended_to(tmp_path, capsys):
    ref_db, db = tmp_path / "ref.db", tmp_path / "runs.db"
    assert run_cli(EXPERT + ["--db", ref_db, "--label", "x"], capsys)[0] == 0
    assert run_cli(EXPERT + ["--db", db, "--label", "x"], capsys)[0] == 0
    (ref,), (run_id,) = run_ids(ref_db), run_ids(db)
    emulate_crash(db, run_id, keep=1, partial_steps=4)  # episode 1 to be played again
    make_old(db)

    # readers: the report, show and its replay page, none of which writes the column
    code, out, err = run_cli(["report", "--db", db, "--run", run_id], capsys)
    assert code == 0, err
    code, out, err = run_cli(["show", run_id, "--episode", "0", "--db", db], capsys)
    assert code == 0, err
    page = tmp_path / "old.html"
    code, _, err = run_cli(["show", run_id, "--episode", "0", "--html", page, "--db", db], capsys)
    assert code == 0, err
    assert '"plans":null' in page.read_text()
    with Registry(db, create=False) as registry:
        assert "plan" not in registry.db["decisions"].columns_dict
    assert "plan" not in columns(db)

    # a writer: the resume adds the column and plays the missing episode with plans
    code, out, err = run_cli(["eval", "--resume", run_id, "--db", db], capsys)
    assert code == 0, err
    assert columns(db) == list(DECISION_COLUMNS)
    got = plans(db, run_id)
    assert all(p is None for ep, _, p in got if ep == 0)  # recorded before the column
    assert all(Plan.from_json(p).actions[0] == a for ep, a, p in got if ep == 1)
    # the records are those of a run that never stopped (old rows: no plan)
    ref_eps, ref_decs = records(ref_db, ref)
    eps, decs = records(db, run_id)
    assert eps == ref_eps
    plan_at = COMPARED.index("plan")
    assert [d[:plan_at] for d in decs] == [d[:plan_at] for d in ref_decs]
    assert [d[plan_at] for d in decs if d[0] == 1] == [d[plan_at] for d in ref_decs if d[0] == 1]

    # and a new run appends to the once-old registry
    assert run_cli(EXPERT + ["--db", db, "--label", "y"], capsys)[0] == 0
    new = run_ids(db)[-1]
    assert all(p is not None for _, _, p in plans(db, new))
    code, out, err = run_cli(["report", "--db", db, "--all"], capsys)
    assert code == 0, err


def test_two_writers_opening_an_old_registry_add_the_column_once(tmp_path, capsys):
    db = tmp_path / "runs.db"
    assert run_cli(EXPERT + ["--db", db, "--label", "x"], capsys)[0] == 0
    make_old(db)
    with Registry(db) as a, Registry(db) as b:
        assert "plan" in a.db["decisions"].columns_dict
        assert "plan" in b.db["decisions"].columns_dict
    assert columns(db).count("plan") == 1
