"""The replay page in a real browser: Debian's chromium driven by Playwright.

Real episodes are recorded (as in ``test_replay``), their pages written with
``show --html`` and opened from ``file://``. Every test fails on a console error, an
uncaught exception or a request for anything but the page itself. The state the page
draws is read back from its data attributes (``#board[data-cells]``: one character per
cell, ``.`` empty, ``#`` settled, ``P`` the played piece, ``G`` a candidate's ghost;
``#replay[data-step]``, ``[data-action]``, ...) and compared with the registry's rows
after the slider, the buttons and the keys move it.

Without playwright or chromium the tests skip with the reason; with
``DIFFTETRIS_REQUIRE_BROWSER=1`` (CI) they fail instead. ``make browser-deps`` installs both.
"""

from __future__ import annotations

import os
import shutil
import tempfile
from pathlib import Path

import numpy as np
import pytest
from analysis.test_replay import bits, lock_and_clear, record, rows, synthetic_episode
from helpers import run_cli

from difftetris_cli.analysis import replay as RP
from difftetris_cli.game import engine as T

CHROMIUM = os.environ.get("DIFFTETRIS_CHROMIUM", "/usr/bin/chromium")
"""The browser the tests drive (Debian's package; Playwright downloads none)."""
CHROMIUM_ARGS = [
    "--no-sandbox",  # chromium refuses to start as root with its sandbox
    "--headless", "--disable-gpu", "--no-first-run",
    # a closed network: no update checks, component downloads or sync to wait for
    "--disable-background-networking", "--disable-component-update", "--disable-sync",
]
REQUIRED = os.environ.get("DIFFTETRIS_REQUIRE_BROWSER") == "1"


def missing_browser() -> str | None:
    try:
        import playwright.sync_api  # noqa: F401
    except ImportError:
        return "playwright is not installed (make browser-deps)"
    if shutil.which(CHROMIUM) is None:
        return f"no chromium at {CHROMIUM} (make browser-deps)"
    return None


@pytest.fixture(scope="module")
def context():
    """One headless chromium with a fresh profile folder for the module."""
    reason = missing_browser()
    if reason is not None:
        if REQUIRED:
            pytest.fail(f"DIFFTETRIS_REQUIRE_BROWSER=1 but {reason}")
        pytest.skip(reason)
    from playwright.sync_api import sync_playwright

    with tempfile.TemporaryDirectory(prefix="difftetris-chromium-") as profile, \
            sync_playwright() as p:
        ctx = p.chromium.launch_persistent_context(
            profile, executable_path=CHROMIUM, headless=True, args=CHROMIUM_ARGS,
            viewport={"width": 1280, "height": 1000})
        yield ctx
        ctx.close()


@pytest.fixture(scope="module")
def recorded(tmp_path_factory):
    db = tmp_path_factory.mktemp("replay-browser") / "runs.db"
    return db, record(db)


class Page:
    """A replay page open in the browser, with what went wrong collected as it runs."""

    def __init__(self, context, path: Path):
        self.page = context.new_page()
        self.problems: list[str] = []
        self.page.on("console", lambda m: self.problems.append(f"console {m.type}: {m.text}")
                     if m.type in ("error", "warning") else None)
        self.page.on("pageerror", lambda e: self.problems.append(f"page error: {e}"))
        self.page.on("request", lambda r: None if r.url == path.as_uri()
                     else self.problems.append(f"request: {r.url}"))
        self.page.goto(path.as_uri())
        self.page.wait_for_selector("#replay[data-ready='1']", timeout=10_000)

    def state(self) -> dict:
        return self.page.evaluate("""() => {
            const r = document.getElementById('replay').dataset;
            const b = document.getElementById('board').dataset;
            return {index: +r.index, step: +r.step, action: +r.action, chosen: +r.chosen,
                    piece: +r.piece, score: +r.score, playing: r.playing || '0',
                    cells: b.cells, ghosts: b.ghosts};
        }""")

    def key(self, key: str, times: int = 1) -> dict:
        for _ in range(times):
            self.page.keyboard.press(key)
        return self.state()

    def close(self) -> None:
        self.page.close()
        assert self.problems == []


def cells_of(state: dict, kind: str) -> set[int]:
    return {i for i, ch in enumerate(state["cells"]) if ch == kind}


def check_decision(state: dict, decs, points_before: list[int]) -> None:
    """What the page draws at its current index is the registry's decision there."""
    i = state["index"]
    d = decs[i]
    assert (state["step"], state["action"], state["chosen"], state["piece"]) == \
        (d["step"], d["action"], d["chosen"], d["piece"])
    assert len(state["cells"]) == 200 and set(state["cells"]) <= set(".#PG")
    assert cells_of(state, "#") == set(bits(d["board"]))  # the board before the decision
    played = cells_of(state, "P")
    assert len(played) == 4
    if i + 1 < len(decs):  # the drawn piece, locked and cleared, is the next board
        assert lock_and_clear(set(bits(d["board"])), played) == set(bits(decs[i + 1]["board"]))
    assert state["score"] == points_before[i] + d["points"]


def placed(d, action: int) -> set[int]:
    """The cells of ``action`` in decision ``d``, checked against the game's own drop."""
    board = T.unpack_board_bytes(d["board"])
    cells = set(RP.placement_cells(board, d["piece"], action))
    after = T.place(board[None], np.array([d["piece"]]), np.array([action]))[0][0]
    assert lock_and_clear(set(bits(d["board"])), cells) == set(np.flatnonzero(after.reshape(-1)))
    return cells


def open_page(context, recorded, tmp_path, capsys, kind: str, *extra) -> tuple[Page, list]:
    db, ids = recorded
    path = tmp_path / f"{kind}.html"
    code, _, err = run_cli(["show", ids[kind], "--episode", "0", "--html", path, "--db", db,
                            *extra], capsys)
    assert code == 0, err
    return Page(context, path), [dict(r) for r in rows(db, ids[kind])]


def test_slider_buttons_and_keys_show_the_registry(context, recorded, tmp_path, capsys):
    page, decs = open_page(context, recorded, tmp_path, capsys, "plans")
    n = len(decs)
    points_before = list(np.cumsum([0] + [d["points"] for d in decs])[:-1])
    check = lambda s: check_decision(s, decs, points_before)  # noqa: E731
    s = page.state()
    assert s["index"] == 0 and cells_of(s, "G") == set()  # plans: no ghost is known
    check(s)
    s = page.key("ArrowRight", 3)
    assert s["index"] == 3
    check(s)
    assert page.key("ArrowLeft")["index"] == 2
    assert page.key("Shift+ArrowRight")["index"] == 12
    check(page.state())
    s = page.key("End")
    assert s["index"] == n - 1
    check(s)
    assert page.key("ArrowRight")["index"] == n - 1  # stays at the end
    assert page.key("Home")["index"] == 0
    # every decision, one key press at a time (line clears included: they change the score
    # and make the next board more than this one plus the piece)
    assert any(d["lines"] for d in decs)
    for i in range(1, n):
        s = page.key("ArrowRight")
        assert s["index"] == i
        check(s)
    page.key("Home")

    # the slider, clicked in its middle, and then stepped by a key while it has the focus
    box = page.page.locator("#slider").bounding_box()
    page.page.mouse.click(box["x"] + box["width"] / 2, box["y"] + box["height"] / 2)
    s = page.state()
    assert abs(s["index"] - (n - 1) / 2) <= 2
    check(s)
    assert page.key("ArrowRight")["index"] == s["index"] + 1  # one step, not two
    check(page.state())

    page.page.click("#prev")
    assert page.state()["index"] == s["index"]
    page.page.click("#last")
    assert page.state()["index"] == n - 1

    # the decisions of largest regret: the first jump is the registry's largest
    regret = [d["regret"] for d in decs]
    order = sorted(range(n), key=lambda i: (-regret[i], i))
    page.page.click("#jumps button >> nth=0")
    s = page.state()
    assert s["index"] == order[0] and regret[order[0]] > 0
    check(s)
    assert page.key("r")["index"] == order[1]

    # clicking the score curve jumps to that step
    box = page.page.locator("#score-chart").bounding_box()
    page.page.mouse.click(box["x"] + 2, box["y"] + box["height"] / 2)
    assert page.state()["index"] == 0

    # play advances on its own, space pauses it
    page.page.locator("body").focus()
    s = page.key(" ")
    assert s["playing"] == "1"
    page.page.wait_for_function("+document.getElementById('replay').dataset.index >= 3",
                                timeout=5_000)
    s = page.key(" ")
    assert s["playing"] == "0"
    page.page.wait_for_timeout(300)
    assert page.state()["index"] == s["index"]
    check(page.state())
    page.close()


def test_action_candidates_are_drawn_as_ghosts(context, recorded, tmp_path, capsys):
    page, decs = open_page(context, recorded, tmp_path, capsys, "actions", "--step", "10")
    s = page.state()
    assert s["index"] == 10
    for _ in range(3):
        d = decs[s["index"]]
        scores = np.frombuffer(d["rollout_scores"], dtype="<f4")
        critic = np.frombuffer(d["dqn_values"], dtype="<f4")
        ranked = sorted((c for c in range(40) if np.isfinite(scores[c])),
                        key=lambda c: (-scores[c], c))[:RP.REPLAY_TOP]
        if d["chosen"] not in ranked:
            ranked.append(d["chosen"])
        assert [int(c) for c in s["ghosts"].split()] == ranked
        union = set().union(*(placed(d, c) for c in ranked))
        assert cells_of(s, "G") | cells_of(s, "P") <= union
        assert cells_of(s, "P") == placed(d, d["action"])
        # hovering one candidate's row shows its ghost alone
        other = next(c for c in ranked if c != d["chosen"])
        page.page.hover(f"#cands tbody tr[data-candidate='{other}']")
        s = page.state()
        assert s["ghosts"] == str(other)
        assert cells_of(s, "G") == placed(d, other) - cells_of(s, "P")
        # the chosen candidate's row shows its rollout and critic values
        row = page.page.inner_text(f"#cands tbody tr[data-candidate='{d['chosen']}']")
        assert f"{scores[d['chosen']]:.3f}" in row and f"{critic[d['chosen']]:.3f}" in row
        assert "chosen" in row
        page.page.mouse.move(0, 0)
        s = page.key("ArrowRight")
    page.close()


def test_a_full_episode_opens_fast(context, tmp_path):
    """2000 decisions at K=64 with critic values: under 2.5 MB, ready well under 2 s."""
    decs = synthetic_episode(2000, 64)
    path = tmp_path / "full.html"
    size = RP.write_replay(path, {"run_id": "eval-full", "label": "full", "config": "{}"},
                           None, decs)
    assert size < 2.5e6
    page = Page(context, path)
    timing = page.page.evaluate("""() => {
        const nav = performance.getEntriesByType('navigation')[0];
        return {load: nav.loadEventEnd, ready: +document.getElementById('replay').dataset.readyMs};
    }""")
    assert 0 < timing["ready"] < 2000 and 0 < timing["load"] < 2000, timing
    assert page.key("End")["index"] == 1999
    assert page.state()["cells"].count("#") == len(bits(decs[-1]["board"]))
    page.close()
