"""DESIGN §11's at-cap share of a run with no finished episode: unknown (NaN in the row,
null in json, "—" in the markdown table), never 0%. A run that started and recorded
nothing is reported with ``--run``, beside a run whose episodes all ended early (0%)."""

from __future__ import annotations

import json
import math

import pytest
from helpers import run_cli

from difftetris_cli.analysis import table as TB
from difftetris_cli.runs.registry import Registry

from .test_score_metrics import _build

NONE_AT_CAP = [(2, "game_over", [1, 0]), (0, "game_over", [0])]


@pytest.fixture
def db(tmp_path):
    path = tmp_path / "runs.db"
    ids = _build(path, {"early": NONE_AT_CAP})
    with Registry(path) as reg:  # started, nothing finished (a run cut off at once)
        ids["nothing"] = reg.start_run("eval", {"planner": "expert", "seed": 0,
                                                "max_steps": 4, "episodes": 3},
                                       label="nothing")
    return path, ids


def test_at_cap_of_a_run_without_episodes_is_unknown(db, capsys):
    path, ids = db
    with Registry(path, create=False) as reg:
        run = next(r for r in TB.eval_runs(reg) if r["run_id"] == ids["nothing"])
        row = TB.run_row(reg, run)
        early = TB.run_row(reg, next(r for r in TB.eval_runs(reg)
                                     if r["run_id"] == ids["early"]))
    assert row["episodes"] == 0 and math.isnan(row["pct_at_cap"])
    assert early["pct_at_cap"] == 0.0  # no episode at the cap: a real 0%
    code, out, err = run_cli(["report", "--db", path, "--format", "json",
                              "--run", ids["nothing"], "--run", ids["early"]], capsys)
    assert code == 0, err
    rows = {r["label"]: r for r in json.loads(out)}
    assert rows["nothing"]["pct_at_cap"] is None and rows["early"]["pct_at_cap"] == 0.0
    code, out, err = run_cli(["report", "--db", path, "--format", "markdown",
                              "--run", ids["nothing"], "--run", ids["early"]], capsys)
    assert code == 0, err
    lines = out.splitlines()
    col = [c.strip() for c in lines[0].split("|")].index("At cap")
    cells = {ln.split("|")[1].strip(): ln.split("|")[col].strip() for ln in lines[2:]
             if ln.startswith("|")}
    assert cells["nothing"] == "—" and cells["early"] == "0%"
