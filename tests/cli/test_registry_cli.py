"""The run registry (DESIGN §7), `eval --planner expert` and `gen-data` (§3), and bad input."""

from __future__ import annotations

import datetime as dt
import hashlib
import json
import math
import sqlite3
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import reference as ref
import typer.main
from helpers import connect, run_cli, snapshot

import difftetris_cli
from difftetris_cli import __version__
from difftetris_cli.cli import app, main
from difftetris_cli.game import engine as T
from difftetris_cli.game.expert import expert_scores

SPEC_COLUMNS = {
    "runs": {"run_id", "command", "label", "config", "config_hash", "version", "git_commit",
             "status", "started_at", "finished_at"},
    "artifacts": {"path", "sha256", "kind", "run_id", "meta"},
    "episodes": {"run_id", "episode", "seed", "score", "lines", "steps", "termination"},
    "decisions": {"run_id", "episode", "step", "piece", "next_piece", "board", "action",
                  "chosen", "n_usable", "masked_fraction", "rollout_scores", "dqn_values",
                  "regret", "latency_ms", "lines", "points"},
}
SPEC_KEYS = {"runs": ["run_id"], "episodes": ["run_id", "episode"],
             "decisions": ["run_id", "episode", "step"]}
NOT_CONFIG = {"db", "resume", "format"}  # where the run is stored / which run to continue /
# how eval prints its closing summary


def parse_utc(text: str) -> dt.datetime:
    t = dt.datetime.fromisoformat(text)
    assert t.utcoffset() == dt.timedelta(0), text
    return t


def command_options(name: str) -> dict[str, object]:
    cmd = typer.main.get_command(app).commands[name]
    return {p.name: p.default for p in cmd.params}


def check_config(config: dict, command: str, given: dict[str, object]) -> None:
    """Every option of the command is in the config, with its given value or its default."""
    for name, default in command_options(command).items():
        if name in NOT_CONFIG:
            continue
        assert name in config, f"option {name} missing from the {command} config"
        assert config[name] == given.get(name, default), name


def check_run_row(row: sqlite3.Row, command: str) -> None:
    assert row["command"] == command and row["status"] == "complete"
    assert isinstance(row["config_hash"], str) and len(row["config_hash"]) >= 8
    int(row["config_hash"], 16)
    assert row["version"] == __version__
    package = Path(difftetris_cli.__file__).resolve().parent
    head = subprocess.run(["git", "-C", str(package), "rev-parse", "HEAD"],
                          capture_output=True, text=True, check=False).stdout.strip()
    if len(head) == 40:
        assert row["git_commit"] == head
    else:
        assert row["git_commit"] is None or len(row["git_commit"]) == 40
    assert parse_utc(row["started_at"]) <= parse_utc(row["finished_at"])


# ============================================================================ eval
# the section-2 expert, so that the decisions replay on the slow reference's scores
EVAL_ARGS = ["eval", "--planner", "expert", "--expert-eval", "heuristic", "--episodes", "2",
             "--max-steps", "20", "--label", "expert-test"]


@pytest.fixture(scope="module")
def eval_db(tmp_path_factory):
    db = tmp_path_factory.mktemp("eval") / "runs.db"
    main(EVAL_ARGS + ["--db", str(db)])
    return db


def test_registry_tables_and_columns(eval_db):
    conn = connect(eval_db)
    for table, cols in SPEC_COLUMNS.items():
        info = conn.execute(f"PRAGMA table_info({table})").fetchall()
        names = {r["name"] for r in info}
        assert cols <= names, f"{table} lacks {cols - names}"
        if table in SPEC_KEYS:
            pk = [r["name"] for r in sorted(info, key=lambda r: r["pk"]) if r["pk"]]
            assert pk == SPEC_KEYS[table]
    assert conn.execute("PRAGMA journal_mode").fetchone()[0] == "wal"


def test_eval_run_row(eval_db):
    conn = connect(eval_db)
    (row,) = conn.execute("SELECT * FROM runs").fetchall()
    check_run_row(row, "eval")
    assert row["label"] == "expert-test"
    config = json.loads(row["config"])
    check_config(config, "eval", {"planner": "expert", "expert_eval": "heuristic",
                                  "episodes": 2, "max_steps": 20,
                                  "label": "expert-test"})


def test_eval_episodes_rows(eval_db):
    conn = connect(eval_db)
    (run_id,) = conn.execute("SELECT run_id FROM runs").fetchone()
    eps = conn.execute("SELECT * FROM episodes ORDER BY episode").fetchall()
    assert [e["episode"] for e in eps] == [0, 1]
    for e in eps:
        assert e["run_id"] == run_id and e["seed"] == 0
        n = conn.execute("SELECT COUNT(*) FROM decisions WHERE run_id = ? AND episode = ?",
                         [run_id, e["episode"]]).fetchone()[0]
        assert n == e["steps"]  # one decision per placement (no infeasible action here)
        assert e["termination"] in ("game_over", "max_steps")
        assert e["steps"] <= 20
        sums = conn.execute("SELECT SUM(points), SUM(lines) FROM decisions WHERE run_id = ? "
                            "AND episode = ?", [run_id, e["episode"]]).fetchone()
        assert (sums[0], sums[1]) == (e["score"], e["lines"])


def test_eval_decisions_replay_on_the_reference(eval_db):
    """Each decision row is the state of the real game before it, and its scores are the
    expert's: replay every episode on the reference engine from the episode's pieces."""
    conn = connect(eval_db)
    for ep in (0, 1):
        rows = conn.execute("SELECT * FROM decisions WHERE episode = ? ORDER BY step",
                            [ep]).fetchall()
        assert [r["step"] for r in rows] == list(range(len(rows)))
        rng = T.episode_rng(0, ep)
        seq = [int(rng.integers(7)) for _ in range(len(rows) + 1)]
        board = [[False] * 10 for _ in range(20)]
        over = False
        for t, r in enumerate(rows):
            assert not over
            assert (r["piece"], r["next_piece"]) == (seq[t], seq[t + 1])
            blob = r["board"]
            assert isinstance(blob, bytes) and len(blob) == 25
            assert blob == np.packbits(ref.to_array(board).reshape(-1)).tobytes()
            scores = np.frombuffer(r["rollout_scores"], dtype="<f4")
            assert scores.shape == (40,)
            valid = ref.valid_actions(board, r["piece"])
            assert np.isfinite(scores).tolist() == valid
            assert np.all(scores[~np.array(valid)] == -np.inf)
            want = expert_scores(T.pack_rows(ref.to_array(board)[None]), r["piece"],
                                 r["next_piece"], "heuristic", 100.0).scores
            np.testing.assert_array_equal(scores, want.astype(np.float32))
            if t in (0, len(rows) // 2):
                brute = np.array(ref.expert_scores(board, r["piece"], r["next_piece"]))
                np.testing.assert_allclose(scores, brute.astype(np.float32), rtol=1e-6)
            assert r["action"] == r["chosen"]
            assert valid[r["action"]] and scores[r["action"]] == scores.max()
            assert r["regret"] == 0.0
            assert r["n_usable"] == sum(valid)
            assert 0.0 <= r["masked_fraction"] <= 1.0
            assert r["dqn_values"] is None
            assert r["latency_ms"] >= 0.0
            board, lines, over = ref.place(board, r["piece"], r["action"])
            assert (r["lines"], r["points"]) == (lines, ref.POINTS[lines])
        ep_row = conn.execute("SELECT * FROM episodes WHERE episode = ?", [ep]).fetchone()
        dead = over or not any(ref.valid_actions(board, seq[len(rows)]))
        assert ep_row["termination"] == ("game_over" if dead else "max_steps")


def test_eval_summary_on_stdout_and_config_hash(tmp_path, capsys):
    db = tmp_path / "runs.db"
    args = ["eval", "--planner", "expert", "--episodes", "1", "--max-steps", "5",
            "--db", str(db)]
    outs = []
    for extra in ([], [], ["--seed", "1"]):
        code, out, _ = run_cli(args + extra, capsys)
        assert code == 0
        assert len(out.strip().splitlines()) == 1
        outs.append(json.loads(out))
    conn = connect(db)
    hashes = {r["run_id"]: r["config_hash"] for r in conn.execute("SELECT * FROM runs")}
    a, b, c = (hashes[o["run_id"]] for o in outs)
    assert a == b != c


# ============================================================================ gen-data
GEN = {"episodes": 5, "max_steps": 40, "horizon": 4, "expert_eval": "heuristic"}


def gen_args(variant: str, out: Path, db: Path) -> list[str]:
    return ["gen-data", "--episodes", "5", "--max-steps", "40", "--horizon", "4",
            "--expert-eval", "heuristic",  # replayed on the section-2 reference below
            "--variant", variant, "--out", str(out), "--db", str(db)]


@pytest.fixture(scope="module")
def teacher_episodes():
    """The 5 teacher episodes, replayed on the reference engine with the expert's choices."""
    episodes = []
    for ep in range(5):
        rng = T.episode_rng(0, ep)
        piece, nxt = int(rng.integers(7)), int(rng.integers(7))
        board = [[False] * 10 for _ in range(20)]
        rec = {"boards": [], "pieces": [], "next": [], "actions": [], "holes": [], "score": 0}
        while True:
            a = expert_scores(T.pack_rows(ref.to_array(board)[None]), piece, nxt, "heuristic",
                              100.0).action
            rec["boards"].append(ref.to_array(board))
            rec["pieces"].append(piece)
            rec["next"].append(nxt)
            rec["actions"].append(a)
            rec["holes"].append(ref.features(board)[0])
            board, lines, over = ref.place(board, piece, a)
            rec["score"] += ref.POINTS[lines]
            piece, nxt = nxt, int(rng.integers(7))
            if over or not any(ref.valid_actions(board, piece)) or len(rec["actions"]) == 40:
                rec["termination"] = "max_steps" if not over and any(
                    ref.valid_actions(board, piece)) else "game_over"
                break
        rec["holes"].append(ref.features(board)[0])
        episodes.append(rec)
    return episodes


@pytest.fixture(scope="module")
def gen_runs(tmp_path_factory):
    root = tmp_path_factory.mktemp("gen")
    db = root / "runs.db"
    for variant in ("loose", "strict"):
        main(gen_args(variant, root / f"{variant}.npz", db))
    return root, db


def load_npz(path: Path) -> tuple[dict[str, np.ndarray], dict]:
    with np.load(path, allow_pickle=False) as z:
        arrays = {k: z[k] for k in z.files}
    return arrays, json.loads(str(arrays.pop("meta")))


def kept_episodes(episodes, pct: float) -> list[int]:
    n = max(1, int(round(len(episodes) * pct / 100)))
    order = sorted(range(len(episodes)), key=lambda e: (-episodes[e]["score"], e))
    return sorted(order[:n])


def expected_steps(rec, strict: bool, horizon: int = 4) -> list[int]:
    n = len(rec["actions"])
    if not strict:
        return list(range(n))
    adds = [rec["holes"][t + 1] > rec["holes"][t] for t in range(n)]
    return [t for t in range(n) if not any(adds[t + j] for j in range(horizon) if t + j < n)]


@pytest.mark.parametrize("variant", ["loose", "strict"])
def test_gen_data_windows(gen_runs, teacher_episodes, variant):
    root, _ = gen_runs
    arrays, meta = load_npz(root / f"{variant}.npz")
    n = len(arrays["actions"])
    assert arrays["boards"].shape == (n, 20, 10) and arrays["boards"].dtype == bool
    for key in ("pieces", "next_pieces", "episode", "step"):
        assert arrays[key].shape == (n,)
    assert arrays["actions"].shape == arrays["valid"].shape == (n, 4)
    assert arrays["valid"].dtype == bool
    assert meta["variant"] == variant
    strict = variant == "strict"
    assert meta["top_pct"] == (10 if strict else 20) and meta["board_health"] is strict
    keep = kept_episodes(teacher_episodes, meta["top_pct"])
    assert sorted(set(arrays["episode"].tolist())) == keep
    for e in keep:
        rec = teacher_episodes[e]
        length = len(rec["actions"])
        sel = np.flatnonzero(arrays["episode"] == e)
        steps = arrays["step"][sel].tolist()
        assert steps == expected_steps(rec, strict)
        for i, t in zip(sel, steps, strict=True):
            np.testing.assert_array_equal(arrays["boards"][i], rec["boards"][t])
            assert arrays["pieces"][i] == rec["pieces"][t]
            assert arrays["next_pieces"][i] == rec["next"][t]
            for j in range(4):
                assert arrays["valid"][i, j] == (t + j < length)  # False exactly past the end
                if t + j < length:
                    assert arrays["actions"][i, j] == rec["actions"][t + j]
    if strict:
        loose, _ = load_npz(root / "loose.npz")
        assert 0 < n < len(loose["actions"])  # the hole filter really removed windows


def test_gen_data_metadata_and_artifacts(gen_runs, teacher_episodes):
    root, db = gen_runs
    conn = connect(db)
    runs = conn.execute("SELECT * FROM runs ORDER BY started_at, rowid").fetchall()
    assert len(runs) == 2
    scores = [r["score"] for r in teacher_episodes]
    steps = [len(r["actions"]) for r in teacher_episodes]
    at_cap = [r["termination"] == "max_steps" for r in teacher_episodes]
    for run, variant in zip(runs, ("loose", "strict"), strict=True):
        check_run_row(run, "gen-data")
        out = root / f"{variant}.npz"
        check_config(json.loads(run["config"]), "gen-data",
                     {**GEN, "variant": variant, "out": str(out)})
        (art,) = conn.execute("SELECT * FROM artifacts WHERE run_id = ?",
                              [run["run_id"]]).fetchall()
        assert art["kind"] == "dataset"
        assert Path(art["path"]).resolve() == out.resolve()
        assert art["sha256"] == hashlib.sha256(out.read_bytes()).hexdigest()
        _, meta = load_npz(out)
        assert json.loads(art["meta"])["variant"] == variant
        teacher = meta["teacher"]
        assert teacher["mean_score"] == pytest.approx(np.mean(scores))
        assert teacher["mean_steps"] == pytest.approx(np.mean(steps))
        assert teacher["share_at_cap"] == pytest.approx(np.mean(at_cap))
        assert meta["config"]["seed"] == 0 and meta["config"]["episodes"] == 5
        assert meta["expert"]["evaluation"] == "heuristic"


# ============================================================================ bad input
def make_db(tmp_path: Path, kind: str) -> Path:
    if kind == "text":
        p = tmp_path / "notes.db"
        p.write_text("these are my notes, not a database\n")
    elif kind == "directory":
        p = tmp_path / "a_folder.db"
        p.mkdir()
        (p / "keep.txt").write_text("x")
    elif kind == "foreign":
        p = tmp_path / "other.db"
        conn = sqlite3.connect(str(p))
        conn.execute("CREATE TABLE customers (id INTEGER PRIMARY KEY, name TEXT)")
        conn.execute("INSERT INTO customers (name) VALUES ('ada')")
        conn.commit()
        conn.close()
    else:
        p = tmp_path / "runs.db"
    return p


def eval_bad(db: Path, tmp_path: Path, **over) -> list[str]:
    opts = {"--episodes": "1", "--max-steps": "5"} | over
    return ["eval", "--planner", "expert", *[s for kv in opts.items() for s in kv],
            "--db", str(db)]


def gen_bad(db: Path, tmp_path: Path, **over) -> list[str]:
    opts = {"--episodes": "2", "--max-steps": "5", "--out": str(tmp_path / "d.npz")} | over
    return ["gen-data", *[s for kv in opts.items() for s in kv], "--db", str(db)]


BAD = [
    pytest.param("eval", "fresh", {"--episodes": "0"}, id="eval-episodes-0"),
    pytest.param("eval", "fresh", {"--max-steps": "-3"}, id="eval-max-steps-negative"),
    pytest.param("eval", "fresh", {"--max-steps=-3": None}, id="eval-max-steps=-3"),
    pytest.param("gen-data", "fresh", {"--episodes": "0"}, id="gen-data-episodes-0"),
    pytest.param("gen-data", "fresh", {"--max-steps": "-1"}, id="gen-data-max-steps-negative"),
    pytest.param("gen-data", "fresh", {"--out": "MISSING/sub/d.npz"}, id="gen-data-out-missing"),
    *[pytest.param(cmd, kind, {}, id=f"{cmd}-db-{kind}") for cmd in ("eval", "gen-data")
      for kind in ("text", "directory", "foreign")],
]


@pytest.mark.parametrize("command,db_kind,over", BAD)
def test_bad_input_one_line_exit_2_nothing_written(tmp_path, capsys, command, db_kind, over):
    db = make_db(tmp_path, db_kind)
    over = {k: (str(tmp_path / v) if k == "--out" else v) for k, v in over.items()}
    flat = {k: v for k, v in over.items() if v is not None}
    argv = (eval_bad if command == "eval" else gen_bad)(db, tmp_path, **flat)
    argv += [k for k, v in over.items() if v is None]
    before = snapshot(tmp_path)
    code, out, err = run_cli(argv, capsys)
    assert code == 2, err
    lines = err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("Error:"), err
    assert "Traceback" not in err
    assert snapshot(tmp_path) == before  # no db, no dataset, db bytes unchanged
    if db_kind == "foreign":
        conn = sqlite3.connect(str(db))
        assert [r[0] for r in conn.execute("SELECT name FROM sqlite_master")] == ["customers"]
        conn.close()


@pytest.mark.parametrize("db_kind", ["text", "directory", "foreign"])
def test_gen_data_default_out_bad_db_creates_no_data_folder(tmp_path, capsys, monkeypatch,
                                                            db_kind):
    """With the default ``--out data/teacher.npz`` in a folder without ``data/``, a bad
    ``--db`` must fail before anything is created (currently ``data/`` is made first)."""
    monkeypatch.chdir(tmp_path)
    db = make_db(tmp_path, db_kind)
    before = snapshot(tmp_path)
    code, _, err = run_cli(["gen-data", "--episodes", "2", "--max-steps", "5",
                            "--db", db.name], capsys)
    assert code == 2 and err.startswith("Error:")
    assert snapshot(tmp_path) == before, "gen-data created data/ before rejecting --db"


@pytest.mark.parametrize("argv", [
    ["eval", "--planner", "expert", "--episodes", "0"],
    ["gen-data", "--max-steps", "-5"],
])
def test_console_script_bad_input(tmp_path, argv):
    """The real entry point: exit 2, one `Error:` line, no traceback, nothing written."""
    db = tmp_path / "runs.db"
    proc = subprocess.run(
        [sys.executable, "-c", "from difftetris_cli.cli import main; main()", *argv,
         "--db", str(db)],
        capture_output=True, text=True, cwd=tmp_path, timeout=120, check=False)
    assert proc.returncode == 2, proc.stderr
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("Error:"), proc.stderr
    assert list(tmp_path.iterdir()) == []


def test_reference_points_table_is_the_spec():
    assert ref.POINTS == {0: 0, 1: 2, 2: 5, 3: 15, 4: 60}
    assert math.isclose(ref.heuristic_score([[False] * 10 for _ in range(20)], 1), 5.0)
