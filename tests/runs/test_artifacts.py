"""Recording an artifact is idempotent per (run, path, sha256); a path another run rewrites
is another row (two ``gen-data`` runs to one ``--out``: how one data/pipeline.db came to
hold two rows for one teacher_tetris.npz)."""

from __future__ import annotations

import os

from helpers import connect, run_cli

from difftetris_cli.runs.registry import Registry


def _rows(db):
    con = connect(db)
    try:
        return [dict(r) for r in con.execute(
            "SELECT path, sha256, kind, run_id FROM artifacts ORDER BY rowid")]
    finally:
        con.close()


def test_the_same_artifact_of_one_run_is_one_row(tmp_path, monkeypatch):
    db, f = tmp_path / "runs.db", tmp_path / "data.npz"
    f.write_bytes(b"one")
    with Registry(db) as registry:
        run = registry.start_run("gen-data", {"x": 1})
        first = registry.add_artifact(f, "dataset", run, {"n": 1})
        assert registry.add_artifact(f, "dataset", run, {"n": 1}) == first
        monkeypatch.chdir(tmp_path)  # the same file by another name
        assert registry.add_artifact("data.npz", "dataset", run) == first
        assert registry.add_artifact(os.path.join(".", "data.npz"), "dataset", run) == first
    assert _rows(db) == [{"path": str(f.resolve()), "sha256": first, "kind": "dataset",
                          "run_id": run}]


def test_other_bytes_or_another_run_are_other_rows(tmp_path):
    db, f = tmp_path / "runs.db", tmp_path / "data.npz"
    f.write_bytes(b"one")
    with Registry(db) as registry:
        run, other = (registry.start_run("gen-data", {"x": i}) for i in (1, 2))
        a = registry.add_artifact(f, "dataset", run)
        registry.add_artifact(f, "dataset", other)
        f.write_bytes(b"two")
        b = registry.add_artifact(f, "dataset", run)
        registry.add_artifact(f, "dataset", None)
        registry.add_artifact(f, "dataset", None)
    assert a != b
    assert [(r["run_id"], r["sha256"]) for r in _rows(db)] == [
        (run, a), (other, a), (run, b), (None, b)]


def test_gen_data_twice_to_one_path_is_two_runs_each_with_its_row(tmp_path, capsys):
    db, out = tmp_path / "pipeline.db", tmp_path / "teacher.npz"
    args = ["gen-data", "--episodes", "1", "--max-steps", "8", "--horizon", "2", "--top-pct",
            "100", "--out", out, "--db", db]
    for _ in range(2):
        code, _, err = run_cli(args, capsys)
        assert code == 0, err
    rows = _rows(db)
    con = connect(db)
    runs = [r[0] for r in con.execute("SELECT run_id FROM runs ORDER BY rowid")]
    con.close()
    assert len(rows) == 2 and [r["run_id"] for r in rows] == runs
    assert {r["path"] for r in rows} == {str(out.resolve())}
