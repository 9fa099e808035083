"""The chosen plan's ghosts in a real browser (Debian's chromium, as ``test_replay_browser``).

Episodes of every planner are recorded, their pages opened from ``file://`` and stepped
through with →. At every decision the strip "What the planner expected" is read back from
its data attributes (each mini-board's ``data-cells``: ``.`` empty, ``#`` settled, ``G`` the
imagined placement, ``P`` the played one) and compared with the registry: the imagined
boards are the plan replayed from the recorded board (each next one the previous with the
imagined piece locked and full rows cleared, by hand), the real row is the recorded boards
and placements of the next decisions, and the parting step is marked where the plan's
piece or action first differs from what was played.
"""

from __future__ import annotations

import numpy as np
import pytest
from analysis.test_replay import bits, lock_and_clear, rows
from analysis.test_replay_browser import Page, context  # noqa: F401  (the browser fixture)
from analysis.test_replay_plans import PLANNERS, record_plans
from helpers import run_cli

from difftetris_cli.analysis import replay as RP
from difftetris_cli.game import engine as T
from difftetris_cli.planning.base import Plan


@pytest.fixture(scope="module")
def recorded(tmp_path_factory):
    db = tmp_path_factory.mktemp("replay-plans-browser") / "runs.db"
    return db, record_plans(db)


def strip(page) -> dict:
    return page.page.evaluate("""() => {
        const s = document.getElementById('plan-strip');
        const boxes = [...s.querySelectorAll('.mb')].map((b) => ({
            kind: b.dataset.kind, h: +b.dataset.h, cells: b.dataset.cells || '',
            part: b.classList.contains('part'),
            gone: b.querySelector('.gone').hidden ? '' : b.querySelector('.gone').textContent}));
        return {visible: !document.getElementById('plan-panel').hidden, part: +s.dataset.part,
                index: +s.dataset.index, boxes,
                note: document.getElementById('plan-note').textContent};
    }""")


def kinds(cells: str, kind: str) -> set[int]:
    return {i for i, ch in enumerate(cells) if ch == kind}


def played_cells(d) -> set[int]:
    sim = T.placement(T.unpack_board_bytes(d["board"]), d["piece"], d["action"])
    return set(map(int, sim["cells"].reshape(-1).nonzero()[0])) if sim["feasible"] else set()


@pytest.mark.parametrize("name", list(PLANNERS))
def test_the_imagined_plan_is_drawn_beside_what_was_played(context, recorded, tmp_path,  # noqa: F811
                                                          capsys, name):
    db, ids = recorded
    out = tmp_path / f"{name}.html"
    code, _, err = run_cli(["show", ids[name], "--episode", "0", "--html", out, "--db", db],
                           capsys)
    assert code == 0, err
    decs = rows(db, ids[name])
    page = Page(context, out)
    parted = 0
    for i, d in enumerate(decs):
        s = strip(page)
        assert s["visible"] and s["index"] == i
        plan = Plan.from_json(d["plan"])
        part = next((h for h in range(len(plan.actions)) if i + h >= len(decs)
                     or plan.pieces[h] != decs[i + h]["piece"]
                     or plan.actions[h] != decs[i + h]["action"]), len(plan.actions))
        assert s["part"] == part
        parted += part < len(plan.actions)
        imagined = {b["h"]: b for b in s["boxes"] if b["kind"] == "imagined"}
        real = {b["h"]: b for b in s["boxes"] if b["kind"] == "real"}
        board = set(bits(d["board"]))
        for h, (piece, action) in enumerate(zip(plan.pieces, plan.actions, strict=True)):
            box = imagined[h]
            assert box["part"] == (h == part) == real[h]["part"]
            assert kinds(box["cells"], "#") == board  # the board the plan expected
            if action < 0:
                assert box["gone"] == "imagined game over"
                break
            grid = np.zeros(200, dtype=bool)
            grid[list(board)] = True
            sim = T.placement(grid.reshape(20, 10), piece, action)
            assert sim["feasible"]
            ghost = kinds(box["cells"], "G")
            assert ghost == set(map(int, sim["cells"].reshape(-1).nonzero()[0]))
            if h == 0:  # the plan's first step is what was played
                assert ghost == played_cells(d)
            if i + h < len(decs):  # beside it: what was really played at step i + h
                r = decs[i + h]
                assert kinds(real[h]["cells"], "#") == set(bits(r["board"]))
                assert kinds(real[h]["cells"], "P") == played_cells(r)
            else:
                assert real[h]["gone"] == "episode over"
            board = lock_and_clear(board, ghost)
        if i < len(decs) - 1:
            page.key("ArrowRight")
    assert parted > 0 or name == "dqn"  # they part somewhere (a one-step plan never does)
    page.close()


def test_a_run_without_plans_shows_no_strip(context, recorded, tmp_path):  # noqa: F811
    db, ids = recorded
    decs = [{**dict(r), "plan": None} for r in rows(db, ids["causal"])]
    path = tmp_path / "old.html"
    RP.write_replay(path, {"run_id": ids["causal"], "label": "old", "config": "{}"}, None, decs)
    page = Page(context, path)
    assert not strip(page)["visible"]
    page.close()
