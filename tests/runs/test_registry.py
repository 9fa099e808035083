"""``Registry`` as a context manager: the connection closes when the block ends."""

from __future__ import annotations

import sqlite3

import pytest

from difftetris_cli.errors import UserError
from difftetris_cli.runs.registry import Registry


def _closed(registry: Registry) -> bool:
    try:
        registry.db.conn.execute("SELECT 1")
    except sqlite3.ProgrammingError:
        return True
    return False


def test_with_block_gives_the_registry_and_closes_it(tmp_path):
    db = tmp_path / "runs.db"
    with Registry(db) as registry:
        assert isinstance(registry, Registry) and not _closed(registry)
        run_id = registry.start_run("eval", {"seed": 0}, "x")
    assert _closed(registry)
    with Registry(db, create=False) as again:
        assert again.get_run(run_id)["label"] == "x"


def test_an_error_in_the_block_closes_the_registry_and_propagates(tmp_path):
    with pytest.raises(KeyError, match="boom"), Registry(tmp_path / "runs.db") as registry:
        raise KeyError("boom")
    assert _closed(registry)


def test_a_registry_that_cannot_open_raises_before_the_block(tmp_path):
    entered = False
    with pytest.raises(UserError, match="does not exist"):
        with Registry(tmp_path / "missing.db", create=False):
            entered = True
    assert not entered


def test_nested_handles_on_one_file(tmp_path):
    db = tmp_path / "runs.db"
    with Registry(db) as outer:
        with Registry(db) as inner:
            run_id = inner.start_run("eval", {"seed": 1}, "inner")
        assert _closed(inner) and not _closed(outer)
        assert outer.get_run(run_id)["label"] == "inner"
    assert _closed(outer)
