"""``eval --tail search``: the plan's value looks H placements ahead, the unknown ones
enumerated over the 7 pieces instead of imagined.

* H = 3 plays the shipped score planner (``--H 2 --tail expectimax``: the teacher's ply is
  one searched piece) decision for decision, the same actions, slots and values;
* H = 4 searches one more piece and plays otherwise; its recorded plan is the two known
  placements and their pieces (nothing is imagined);
* past ``SEARCH_EXACT_H`` H = 4's search is charged the deaths of its plans played on over
  the imagined futures: where none dies it plays H = 4;
* the tail is refused, one line and exit 2, with another rerank, below H = 2 and above
  ``SEARCH_MAX_H``.
"""

from __future__ import annotations

import json

from helpers import connect, eval_run_id, run_cli

from difftetris_cli.planning.causal.spec import SEARCH_EXACT_H, SEARCH_MAX_H

COMMON = ["eval", "--denoiser", "tetris", "--K", "16", "--rerank", "score", "--episodes", "1",
          "--max-steps", "25", "--seed", "4", "--workers", "1", "--format", "json"]


def run(capsys, db, *extra):
    return eval_run_id([*COMMON, "--db", db, *extra], capsys)


def decisions(db, run_id):
    con = connect(db)
    rows = con.execute("SELECT action, chosen, rollout_scores, plan FROM decisions "
                       "WHERE run_id = ? ORDER BY episode, step", [run_id]).fetchall()
    con.close()
    return rows


def test_h3_search_is_the_shipped_expectimax_and_h4_looks_further(tmp_path, capsys):
    db = tmp_path / "runs.db"
    ply = decisions(db, run(capsys, db, "--H", "2", "--tail", "expectimax"))
    h3 = decisions(db, run(capsys, db, "--H", "3", "--tail", "search"))
    h4 = decisions(db, run(capsys, db, "--H", "4", "--tail", "search"))
    h5 = decisions(db, run(capsys, db, "--H", "5", "--tail", "search", "--max-steps", "3"))
    assert len(h5) == 3
    assert len(ply) == len(h3) == 25
    assert [r[:3] for r in ply] == [r[:3] for r in h3]
    assert [r[2] for r in h4] != [r[2] for r in h3]
    for action, _, _, plan in h4:
        recorded = json.loads(plan)
        assert recorded["actions"][0] == action and len(recorded["actions"]) == 2
        assert len(recorded["pieces"]) == 2


def test_past_the_exact_search_a_low_stack_plays_h4(tmp_path, capsys):
    """The survival check charges only plans whose imagined game ends; from an empty board
    none does in 25 placements, so H = 8 is H = 4 there: the same actions, slots and
    values, bit for bit (the charge itself: tests/game/test_search_ply.py)."""
    db = tmp_path / "runs.db"
    h4 = decisions(db, run(capsys, db, "--H", "4", "--tail", "search", "--futures", "2"))
    h8 = decisions(db, run(capsys, db, "--H", str(SEARCH_EXACT_H + 3), "--tail", "search",
                           "--futures", "2"))
    assert len(h8) == 25 and [r[:3] for r in h8] == [r[:3] for r in h4]
    for action, _, _, plan in h8:
        recorded = json.loads(plan)
        assert recorded["actions"][0] == action and len(recorded["actions"]) == 2


def test_search_is_refused_where_it_cannot_play(tmp_path, capsys):
    db = tmp_path / "runs.db"
    for extra, word in ((["--H", "4", "--tail", "search", "--rerank", "heuristic"], "--tail"),
                        (["--H", "1", "--tail", "search"], "--tail"),
                        (["--H", str(SEARCH_MAX_H + 1), "--tail", "search"], "--H")):
        code, out, err = run_cli([*COMMON, "--db", db, *extra], capsys)
        lines = err.strip().splitlines()
        assert code == 2 and len(lines) == 1 and word in lines[0], err
        assert "Traceback" not in err
