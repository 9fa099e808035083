"""How ``eval`` ends: one line of JSON for a pipe, a short summary for a person.

The expert planner plays a few placements, so each run takes well under a second; the
same seed gives the same episodes, so the text and the JSON of two runs can be compared.
"""

from __future__ import annotations

import json
import sys

from helpers import connect, run_cli

ARGS = ["eval", "--planner", "expert", "--episodes", "2", "--max-steps", "6",
        "--label", "quick look"]


def _eval(tmp_path, capsys, *extra) -> tuple[int, str, str]:
    return run_cli(ARGS + ["--db", tmp_path / "runs.db", *extra], capsys)


def _summary(out: str) -> dict:
    lines = out.strip().splitlines()
    assert len(lines) == 1, out
    return json.loads(lines[0])


def test_piped_output_is_one_json_line(tmp_path, capsys):
    code, out, _ = _eval(tmp_path, capsys)  # capsys's stdout is not a terminal
    assert code == 0
    summary = _summary(out)
    assert summary["episodes"] == 2 and summary["at_cap"] == 2
    assert summary["pct_at_cap"] == 100.0
    code, out, _ = _eval(tmp_path, capsys, "--format", "json")
    assert code == 0 and _summary(out)["mean_score"] == summary["mean_score"]


def test_text_summary_names_the_figures_and_the_next_commands(tmp_path, capsys):
    code, out, _ = _eval(tmp_path, capsys, "--format", "json")
    summary = _summary(out)
    code, out, _ = _eval(tmp_path, capsys, "--format", "text")
    assert code == 0
    conn = connect(tmp_path / "runs.db")
    try:
        run_id = conn.execute("SELECT run_id FROM runs ORDER BY rowid DESC").fetchone()[0]
        ms = conn.execute("SELECT AVG(latency_ms) FROM decisions WHERE run_id = ?",
                          [run_id]).fetchone()[0]
    finally:
        conn.close()
    assert run_id != summary["run_id"]
    assert not out.lstrip().startswith("{")
    assert f"{run_id} (quick look): 2 episodes of expert" in out
    assert f"mean score   {summary['mean_score']:.1f}" in out
    assert "2 of 2 episodes (100%) reached the 6-placement cap" in out
    assert f"ms/decision  {ms:.2f}" in out
    db = str(tmp_path / "runs.db")
    assert f"difftetris report --db {db} --run {run_id}" in out
    assert f"difftetris show {run_id} --episode 0 --html replay.html --db {db}" in out
    assert "--format json" in out


def test_a_terminal_gets_the_text(tmp_path, capsys, monkeypatch):
    monkeypatch.setattr(sys.stdout, "isatty", lambda: True)
    code, out, _ = _eval(tmp_path, capsys)
    assert code == 0 and "at the cap" in out and "Look further:" in out
    code, out, _ = _eval(tmp_path, capsys, "--format", "json")  # the flag wins
    assert code == 0 and _summary(out)["episodes"] == 2


def test_a_bad_format_is_refused_before_anything_runs(tmp_path, capsys):
    code, out, err = _eval(tmp_path, capsys, "--format", "yaml")
    assert code == 2 and out == ""
    assert err.strip().splitlines() == ["Error: --format must be one of text, json (got 'yaml')"]
    assert not (tmp_path / "runs.db").exists()
