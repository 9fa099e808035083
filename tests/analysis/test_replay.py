"""The replay page's Python side: the data it carries against the registry it was made from.

Real episodes are recorded with the shipped checkpoints at small sizes: the v1 diffusion
planner reranked by the critic (K plans, critic values, regret > 0) and the critic as a
greedy planner (candidates are the 40 actions, so their placements are drawn). The
page's data are decoded here with plain numpy and compared with the registry's rows; the
played placement is checked against the *next* decision's board (lock, clear full rows),
which the engine's placement code plays no part in.
"""

from __future__ import annotations

import base64
import json
import math
import re
import sqlite3
from pathlib import Path

import numpy as np
import pytest
from helpers import connect, run_cli, run_ids

from difftetris_cli.analysis import replay as RP
from difftetris_cli.cli import main
from difftetris_cli.game import engine as T
from difftetris_cli.runs.registry import Registry

STEPS = 25


def record(db: Path) -> dict[str, str]:
    """Two real recorded episodes in ``db``: {"plans": v1 run id, "actions": dqn run id}."""
    base = ["eval", "--episodes", "1", "--max-steps", str(STEPS), "--seed", "3", "--db", str(db)]
    main(base + ["--denoiser", "v1", "--K", "8", "--H", "4", "--rerank", "dqn",
                 "--label", "v1 plans"])
    main(base + ["--planner", "dqn", "--label", "dqn actions"])
    plans, actions = run_ids(db)
    return {"plans": plans, "actions": actions}


@pytest.fixture(scope="module")
def recorded(tmp_path_factory):
    db = tmp_path_factory.mktemp("replay") / "runs.db"
    return db, record(db)


def rows(db: Path, run_id: str) -> list[sqlite3.Row]:
    conn = connect(db)
    try:
        return conn.execute("SELECT * FROM decisions WHERE run_id = ? AND episode = 0 "
                            "ORDER BY step", [run_id]).fetchall()
    finally:
        conn.close()


def page_data(path: Path) -> dict:
    """The JSON object inlined in a written page."""
    text = path.read_text()
    m = re.search(r'<script id="replay-data" type="application/json">(.*?)</script>', text,
                  re.S)
    assert m, "the page has no data element"
    return json.loads(m.group(1))


def bits(blob: bytes) -> list[int]:
    """Cells (y * 10 + x) set in a packed board, by hand (most significant bit first)."""
    return [i for i in range(200) if (blob[i // 8] >> (7 - i % 8)) & 1]


def lock_and_clear(filled: set[int], piece: set[int]) -> set[int]:
    """The board after locking ``piece`` cells: full rows removed, the rows above drop."""
    cells = filled | piece
    full = [y for y in range(20) if all(y * 10 + x in cells for x in range(10))]
    out = set()
    for c in cells:
        y, x = divmod(c, 10)
        if y in full:
            continue
        out.add((y + sum(1 for f in full if f > y)) * 10 + x)
    return out


def write(db: Path, run_id: str, out: Path, capsys, *extra) -> dict:
    code, _, err = run_cli(["show", run_id, "--episode", "0", "--html", out, "--db", db,
                            *extra], capsys)
    assert code == 0, err
    assert f"wrote {out}" in err
    return page_data(out)


def unpack(data: dict, key: str, dtype: str, width: int) -> np.ndarray:
    raw = np.frombuffer(base64.b64decode(data[key]), dtype=dtype)
    return raw.reshape(data["n"], width)


@pytest.mark.parametrize("kind", ["plans", "actions"])
def test_page_data_is_the_registry(recorded, tmp_path, capsys, kind):
    db, ids = recorded
    data = write(db, ids[kind], tmp_path / "p.html", capsys)
    decs = rows(db, ids[kind])
    n, k = len(decs), len(decs[0]["rollout_scores"]) // 4
    assert data["n"] == n == STEPS and data["K"] == k == (40 if kind == "actions" else 8)
    assert data["candidates"] == kind
    assert [d["step"] for d in decs] == data["step"]
    for key, col in (("piece", "piece"), ("next", "next_piece"), ("action", "action"),
                     ("chosen", "chosen"), ("n_usable", "n_usable"), ("points", "points"),
                     ("lines", "lines"), ("regret", "regret")):
        assert data[key] == [d[col] for d in decs], key
    assert data["masked"] == pytest.approx([d["masked_fraction"] for d in decs], abs=1e-6)
    boards = unpack(data, "board", "u1", 25)
    rollout = base64.b64decode(data["rollout"])
    critic = base64.b64decode(data["critic"])
    played = unpack(data, "played", "u1", 4)
    ranked = unpack(data, "ranked", "<u2", data["top"] + 1)
    for i, d in enumerate(decs):
        assert boards[i].tobytes() == d["board"]
        assert rollout[4 * k * i: 4 * k * (i + 1)] == d["rollout_scores"]  # verbatim
        assert critic[4 * k * i: 4 * k * (i + 1)] == d["dqn_values"]
        cells = {int(c) for c in played[i] if c != RP.NO_CELL}
        assert len(cells) == 4 and not cells & set(bits(d["board"]))
        if i + 1 < n:  # the played piece, locked and cleared, gives the next board
            assert lock_and_clear(set(bits(d["board"])), cells) == set(bits(decs[i + 1]["board"]))
        scores = np.frombuffer(d["rollout_scores"], dtype="<f4")
        order = sorted((c for c in range(k) if math.isfinite(scores[c])),
                       key=lambda c: (-scores[c], c))[:data["top"]]
        if d["chosen"] not in order:
            order.append(d["chosen"])
        assert [int(c) for c in ranked[i] if c != RP.NO_CANDIDATE] == order
    regret = [d["regret"] for d in decs]
    assert max(regret) > 0  # the critic chose by its own values: some decisions regret it
    top_regret = sorted(range(n), key=lambda i: (-regret[i], i))
    assert data["largest_regret"] == [i for i in top_regret[:RP.REPLAY_LARGEST_REGRET]
                                      if regret[i] > 0]


def test_action_candidates_carry_their_placements(recorded, tmp_path, capsys):
    db, ids = recorded
    data = write(db, ids["actions"], tmp_path / "a.html", capsys, "--top", "3")
    decs = rows(db, ids["actions"])
    ranked = unpack(data, "ranked", "<u2", 4)
    ghosts = unpack(data, "ghosts", "u1", 16).reshape(data["n"], 4, 4)
    for i, d in enumerate(decs):
        filled = set(bits(d["board"]))
        for j, c in enumerate(ranked[i]):
            if c == RP.NO_CANDIDATE:
                continue
            cells = {int(x) for x in ghosts[i, j] if x != RP.NO_CELL}
            # candidate c is action c: its ghost is where the game puts action c
            game_after = T.place(T.unpack_board_bytes(d["board"])[None], np.array([d["piece"]]),
                                 np.array([c]))[0][0]
            assert lock_and_clear(filled, cells) == set(np.flatnonzero(game_after.reshape(-1)))
        if d["chosen"] in list(ranked[i]):  # the chosen candidate's ghost is the played piece
            j = list(ranked[i]).index(d["chosen"])
            assert set(ghosts[i, j]) == set(unpack(data, "played", "u1", 4)[i])


def test_plans_have_no_ghosts(recorded, tmp_path, capsys):
    db, ids = recorded
    data = write(db, ids["plans"], tmp_path / "p.html", capsys)
    assert data["ghosts"] is None  # the registry does not hold the plans' first actions
    assert data["run"]["config"]["rerank"] == "dqn" and data["run"]["config"]["K"] == 8


def test_page_is_self_contained_and_survives_any_label(recorded, tmp_path):
    db, ids = recorded
    registry = Registry(str(db), create=False)
    try:
        run = dict(registry.get_run(ids["plans"]))
        run["label"] = 'evil </script><script>alert("x")</script> & <b>'
        decs = [dict(r) for r in rows(db, ids["plans"])]
        path = tmp_path / "evil.html"
        size = RP.write_replay(path, run, None, decs)
    finally:
        registry.close()
    text = path.read_text()
    assert size == len(text.encode())
    assert text.count("</script>") == 2  # the data element's and the program's, no more
    assert page_data(path)["run"]["label"] == run["label"]
    assert page_data(path)["finished"] is None
    # nothing is fetched: no src/href attributes, no stylesheet links, no imports, no url()
    assert not re.search(r"\b(src|href)\s*=|<link\b|@import|url\(|fetch\(|XMLHttpRequest",
                         text)
    assert "<title>evil &lt;/script&gt;" in text


def test_a_run_recorded_without_todays_config_keys_replays(recorded, tmp_path):
    """Only DESIGN §7's columns are read: a config that lacks every key still replays."""
    db, ids = recorded
    registry = Registry(str(db), create=False)
    try:
        run = dict(registry.get_run(ids["plans"]))
        decs = [{c: r[c] for c in ("episode", "step", "piece", "next_piece", "board", "action",
                                   "chosen", "n_usable", "masked_fraction", "rollout_scores",
                                   "dqn_values", "regret", "latency_ms", "lines", "points")}
                for r in rows(db, ids["plans"])]
    finally:
        registry.close()
    for config in ("{}", None, "not json"):
        payload = RP.replay_payload({**run, "config": config}, None, decs)
        assert payload["candidates"] == "plans" and payload["n"] == len(decs)
    for d in decs:
        d["dqn_values"] = None  # a run without a critic
    assert RP.replay_payload(run, None, decs)["critic"] is None


def synthetic_episode(n: int, k: int) -> list[dict]:
    """``n`` decisions of K=``k`` with random scores and critic values (size checks)."""
    rng = np.random.default_rng(0)
    game = T.TetrisGame(0, 0, n)
    out = []
    for step in range(n):
        scores = rng.normal(size=k).astype("<f4")
        scores[rng.random(k) < 0.1] = -np.inf
        board = game.board.copy()
        valid = np.flatnonzero(T.valid_mask(board[None], np.array([game.piece]))[0])
        action = int(valid[0])
        out.append({"episode": 0, "step": step, "piece": game.piece, "next_piece":
                    game.next_piece, "board": T.pack_board_bytes(board), "action": action,
                    "chosen": 0, "n_usable": k, "masked_fraction": 0.4,
                    "rollout_scores": scores.tobytes(),
                    "dqn_values": rng.normal(size=k).astype("<f4").tobytes(),
                    "regret": float(rng.exponential()), "latency_ms": 10.0,
                    "lines": 0, "points": 0})
        game.step(action)
        if game.done:
            game = T.TetrisGame(0, step + 1, n)
    return out


def test_a_full_episode_stays_small():
    decs = synthetic_episode(2000, 64)
    run = {"run_id": "eval-x", "label": "big", "config": json.dumps({"K": 64})}
    html = RP.render_page(RP.replay_payload(run, None, decs))
    # K=64 rollout and critic float32 arrays are 2 x 512 kB raw; the page is base64 of them
    assert len(html.encode()) < 2.5e6


def test_show_html_errors(recorded, tmp_path, capsys):
    db, ids = recorded
    code, out, err = run_cli(["show", ids["plans"], "--episode", "0", "--html",
                              tmp_path / "a.html", "--gif", tmp_path / "a.gif", "--db", db], capsys)
    assert code == 2 and err.strip().startswith("Error: give one of --gif and --html")
    code, out, err = run_cli(["show", ids["plans"], "--episode", "0", "--html",
                              tmp_path / "missing" / "a.html", "--db", db], capsys)
    assert code == 2 and "does not exist" in err and len(err.strip().splitlines()) == 1
    code, out, err = run_cli(["show", ids["plans"], "--episode", "0", "--step", "7", "--html",
                              tmp_path / "s.html", "--db", db], capsys)
    assert code == 0 and page_data(tmp_path / "s.html")["start"] == 7
