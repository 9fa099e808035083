"""``difftetris improve``: round 0 plays the base planner, round r fits V on the earlier
rounds' games and plays ``--rerank value`` with it; every round is recorded."""

from __future__ import annotations

import json
import sqlite3

from helpers import run_cli

from difftetris_cli.weights import file_sha256


def _improve(tmp_path, rounds: int):
    return ["improve", "--rounds", rounds, "--denoiser", "tetris", "--K", "6", "--H", "3",
            "--episodes", "2", "--max-steps", "25", "--seed", "5", "--steps", "5",
            "--epochs", "1", "--hidden", "8", "--db", tmp_path / "r.db",
            "--out-dir", tmp_path / "vals"]


def test_two_rounds_record_their_runs_values_and_sources(tmp_path, capsys):
    code, out, err = run_cli(_improve(tmp_path, 2), capsys)
    assert code == 0, err
    rounds = [json.loads(line) for line in out.strip().splitlines()]
    assert [r["round"] for r in rounds] == [0, 1]
    assert rounds[0]["value"] is None and rounds[1]["value"] is not None
    conn = sqlite3.connect(tmp_path / "r.db")
    labels = dict(conn.execute("SELECT label, config FROM runs WHERE command = 'eval'"))
    c0, c1 = json.loads(labels["improve round 0"]), json.loads(labels["improve round 1"])
    assert (c0["rerank"], c0["tail"], c0["H"]) == ("score", "expectimax", 2)
    assert (c1["rerank"], c1["H"]) == ("value", 3)
    assert c1["value_sha256"] == file_sha256(rounds[1]["value"])
    # the value of round 1 learned from round 0's games, named by run id and digest
    meta = json.loads((tmp_path / "vals" / "improve_value_r1.json").read_text())
    assert [s["run_id"] for s in meta["sources"]] == [rounds[0]["run_id"]]
    improve_runs = [json.loads(c) for (c,) in conn.execute(
        "SELECT config FROM runs WHERE command = 'improve' ORDER BY started_at")]
    assert [r["round"] for r in improve_runs] == [0, 1]
    assert improve_runs[1]["value_sha256"] == c1["value_sha256"]
    assert improve_runs[1]["train_run"] is not None
    # a third call continues with round 2, trained on rounds 0 and 1
    code, out, err = run_cli(_improve(tmp_path, 1), capsys)
    assert code == 0, err
    assert json.loads(out)["round"] == 2
    meta = json.loads((tmp_path / "vals" / "improve_value_r2.json").read_text())
    assert len(meta["sources"]) == 2
    # the per-round figure reads the rounds back: each round's mean is its episodes' mean
    from difftetris_cli.analysis.figures.rounds import ROUNDS_FIGURE, round_rows
    from difftetris_cli.runs.registry import Registry

    with Registry(tmp_path / "r.db") as registry:
        series, _ = round_rows(registry, registry.runs("eval"))
    got = {r["round"]: r["mean"] for r in series["improve"]}
    for r in (0, 1, 2):
        (run_id,) = conn.execute("SELECT run_id FROM runs WHERE label = ?",
                                 (f"improve round {r}",)).fetchone()
        (mean,) = conn.execute("SELECT AVG(score) FROM episodes WHERE run_id = ?",
                               (run_id,)).fetchone()
        assert got[r] == mean
    code, _, err = run_cli(["report", "--db", tmp_path / "r.db", "--all", "--figures",
                            tmp_path / "figs"], capsys)
    assert code == 0, err
    assert (tmp_path / "figs" / ROUNDS_FIGURE).stat().st_size > 10_000


def test_an_eval_run_already_played_can_stand_as_round_0(tmp_path, capsys):
    db = tmp_path / "r.db"
    code, out, err = run_cli(["eval", "--planner", "expert", "--episodes", "2", "--max-steps",
                              "25", "--seed", "5", "--db", db, "--format", "json"], capsys)
    assert code == 0, err
    base = json.loads(out)["run_id"]
    argv = _improve(tmp_path, 2) + ["--base-run", base]
    code, out, err = run_cli(argv, capsys)
    assert code == 0, err
    rounds = [json.loads(line) for line in out.strip().splitlines()]
    assert [r["round"] for r in rounds] == [0, 1] and rounds[0]["run_id"] == base
    meta = json.loads((tmp_path / "vals" / "improve_value_r1.json").read_text())
    assert [s["run_id"] for s in meta["sources"]] == [base]
    code, _, err = run_cli(_improve(tmp_path, 1) + ["--base-run", "nope"], capsys)
    assert code == 0, err  # round 0 is recorded: the option is not needed again
    code, _, err = run_cli(["improve", "--base-run", "nope", "--db", tmp_path / "o.db",
                            "--out-dir", tmp_path / "v2"], capsys)
    assert code == 2 and "no eval run with that id or label" in err
