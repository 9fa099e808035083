"""The run registry (DESIGN.md §7): one SQLite file, written through sqlite-utils.

Tables ``runs``, ``artifacts``, ``episodes``, ``decisions`` (the public contract)
plus ``metrics`` (training curves) and ``difftetris_meta`` (marks the file as ours).
WAL mode and a busy timeout let several processes write. Every write is one short
``BEGIN IMMEDIATE`` transaction (the write lock is taken up front, so a writer waits
for another instead of failing with "database is locked" on a lock upgrade), retried
if the busy timeout ever runs out. An episode's ``episodes`` row and the last of its
decisions go in one transaction, so a killed process keeps every finished episode;
decisions of an unfinished episode (written as it plays) have no ``episodes`` row and
are discarded when the run is resumed.
"""

from __future__ import annotations

import datetime as _dt
import hashlib
import json
import os
import socket
import sqlite3
import subprocess
import time
import uuid
from collections.abc import Callable, Iterable
from pathlib import Path
from typing import Any

import sqlite_utils

from .. import __version__
from ..errors import UserError
from ..weights import file_sha256

DEFAULT_DB = "runs.db"
"""The registry every command uses without ``--db`` (at the top of the checkout)."""
SCHEMA_VERSION = "1"
BUSY_TIMEOUT_S = 60.0
"""How long one statement waits for another process's write lock."""
LOCK_RETRIES = 20
"""Whole transactions retried after a busy timeout (about 20 minutes of waiting in all)."""

_SCHEMA = """
CREATE TABLE IF NOT EXISTS difftetris_meta (key TEXT PRIMARY KEY, value TEXT);
CREATE TABLE IF NOT EXISTS runs (
    run_id TEXT PRIMARY KEY, command TEXT NOT NULL, label TEXT, config TEXT NOT NULL,
    config_hash TEXT NOT NULL, version TEXT NOT NULL, git_commit TEXT, status TEXT NOT NULL,
    started_at TEXT NOT NULL, finished_at TEXT, error TEXT
);
CREATE TABLE IF NOT EXISTS artifacts (
    path TEXT NOT NULL, sha256 TEXT NOT NULL, kind TEXT NOT NULL, run_id TEXT, meta TEXT,
    created_at TEXT
);
CREATE TABLE IF NOT EXISTS episodes (
    run_id TEXT NOT NULL, episode INTEGER NOT NULL, seed INTEGER NOT NULL,
    score INTEGER NOT NULL, lines INTEGER NOT NULL, steps INTEGER NOT NULL,
    termination TEXT NOT NULL, PRIMARY KEY (run_id, episode)
);
CREATE TABLE IF NOT EXISTS decisions (
    run_id TEXT NOT NULL, episode INTEGER NOT NULL, step INTEGER NOT NULL,
    piece INTEGER NOT NULL, next_piece INTEGER NOT NULL, board BLOB NOT NULL,
    action INTEGER NOT NULL, chosen INTEGER NOT NULL, n_usable INTEGER NOT NULL,
    masked_fraction REAL NOT NULL, rollout_scores BLOB NOT NULL, dqn_values BLOB,
    regret REAL NOT NULL, latency_ms REAL NOT NULL, lines INTEGER NOT NULL,
    points INTEGER NOT NULL, plan TEXT, PRIMARY KEY (run_id, episode, step)
);
CREATE TABLE IF NOT EXISTS metrics (
    run_id TEXT NOT NULL, step INTEGER NOT NULL, key TEXT NOT NULL, value REAL
);
CREATE INDEX IF NOT EXISTS metrics_run ON metrics (run_id, key);
"""
OUR_TABLES = {"difftetris_meta", "runs", "artifacts", "episodes", "decisions", "metrics"}

DECISION_COLUMNS = (
    "run_id", "episode", "step", "piece", "next_piece", "board", "action", "chosen",
    "n_usable", "masked_fraction", "rollout_scores", "dqn_values", "regret", "latency_ms",
    "lines", "points", "plan",
)
ADDED_DECISION_COLUMNS = {"plan": "TEXT"}
"""Nullable ``decisions`` columns added after the first schema. A registry made before
one existed gets it (NULL in its old rows) from its first writer: on a ``create=True``
open and in the transaction of every decisions write (a resumed run opens with
``create=False``); readers never write and take a row without it as NULL. ``plan`` is the
chosen plan as compact JSON, ``{"actions":[a0,...],"pieces":[p0,...]}``
(``planning.base.Plan``; docs/replay.md)."""


def utc_now() -> str:
    return _dt.datetime.now(_dt.UTC).isoformat(timespec="seconds").replace("+00:00", "Z")


def canonical_json(obj: Any) -> str:
    return json.dumps(obj, sort_keys=True, separators=(",", ":"), default=str)


def config_hash(config: dict[str, Any]) -> str:
    """sha256 (first 16 hex) of the canonical JSON of ``config``."""
    return hashlib.sha256(canonical_json(config).encode()).hexdigest()[:16]


sha256_file = file_sha256
"""The sha256 of a file (artifacts, checkpoints, datasets): never cached, so a file
rewritten in place is hashed afresh."""


def git_commit() -> str | None:
    """The commit of the checkout the package runs from, or None when unknown."""
    here = Path(__file__).resolve().parent
    try:
        out = subprocess.run(
            ["git", "-C", str(here), "rev-parse", "HEAD"], capture_output=True, text=True,
            timeout=5, check=False,
        )
    except (OSError, subprocess.SubprocessError):
        return None
    commit = out.stdout.strip()
    return commit if out.returncode == 0 and len(commit) == 40 else None


def new_run_id(command: str) -> str:
    stamp = _dt.datetime.now(_dt.UTC).strftime("%Y%m%dT%H%M%S")
    return f"{command}-{stamp}-{uuid.uuid4().hex[:6]}"


def _start_time(pid: int) -> str | None:
    """The kernel's start time of live process ``pid`` (Linux; None if dead or a zombie).

    With the pid it tells a process apart from a later one that reuses its pid.
    """
    try:
        with open(f"/proc/{pid}/stat") as f:
            fields = f.read().rsplit(")", 1)[1].split()
    except OSError:
        return None
    if len(fields) < 20 or fields[0] in ("Z", "X"):
        return None
    return fields[19]


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    except OSError:
        return False
    return True


def owner_token() -> dict[str, Any]:
    """Who this process is: host, pid and (where known) the pid's start time."""
    return {"host": socket.gethostname(), "pid": os.getpid(),
            "start": _start_time(os.getpid())}


def owner_alive(owner: dict[str, Any]) -> bool | None:
    """Whether the process that claimed a run still runs: None when it is on another host."""
    if owner.get("host") != socket.gethostname():
        return None
    pid = int(owner.get("pid", -1))
    if pid <= 0:
        return False
    if owner.get("start") is not None and os.path.exists("/proc/self/stat"):
        return _start_time(pid) == owner["start"]
    return _pid_alive(pid)


def check_db_path(path: str | os.PathLike) -> Path:
    """Refuse a path that cannot be our registry, before anything is written."""
    p = Path(path)
    if p.is_dir():
        raise UserError(f"--db {p} is a directory, not an SQLite file")
    if p.exists() and p.stat().st_size > 0:
        with open(p, "rb") as f:
            if f.read(16) != b"SQLite format 3\x00":
                raise UserError(f"--db {p} is not an SQLite database")
    elif not p.parent.exists():
        raise UserError(f"--db {p}: folder {p.parent} does not exist")
    return p


class Registry:
    """A handle on one ``runs.db``: one SQLite connection, opened by the constructor.

    Use it as a context manager, ``with Registry(db) as registry: ...``: the connection
    closes when the block ends, however it ends (a registry that cannot be opened raises
    from the constructor, before the block). Each handle has its own connection, so
    handles on the same file nest.
    """

    def __init__(self, path: str | os.PathLike, create: bool = True):
        self.path = check_db_path(path)
        if not create and not self.path.exists():
            raise UserError(f"registry {self.path} does not exist; run an eval first")
        try:
            conn = sqlite3.connect(str(self.path), timeout=BUSY_TIMEOUT_S)
        except sqlite3.Error as exc:
            raise UserError(f"--db {self.path} cannot be opened ({exc})") from None
        try:
            self.db = sqlite_utils.Database(conn)
            names = set(self._retry(self.db.table_names))
            self._check_ours(names, create)
            # Safe in WAL mode: a crashed process loses nothing committed (only a power
            # cut can roll back the last commits); commits then need no fsync each.
            conn.execute("PRAGMA synchronous=NORMAL")
            if create:
                self._retry(lambda: conn.execute("PRAGMA journal_mode=WAL"))
                self._retry(lambda: self.db.executescript(_SCHEMA))
                self._write(lambda: self.db.execute(
                    "INSERT OR IGNORE INTO difftetris_meta (key, value) "
                    "VALUES ('schema_version', ?)", [SCHEMA_VERSION]))
                self._write(self._add_decision_columns)
        except sqlite3.DatabaseError as exc:
            conn.close()
            raise UserError(f"--db {self.path} is not a readable SQLite database ({exc})") from None
        except BaseException:
            conn.close()
            raise

    def _add_decision_columns(self) -> None:
        """Add the ``ADDED_DECISION_COLUMNS`` an older registry lacks (in the caller's
        transaction, so two writers opening one old file add each column once)."""
        have = {row[1] for row in self.db.execute("PRAGMA table_info(decisions)")}
        for name, kind in ADDED_DECISION_COLUMNS.items():
            if name not in have:
                self.db.execute(f"ALTER TABLE decisions ADD COLUMN {name} {kind}")

    def _check_ours(self, names: set[str], create: bool) -> None:
        foreign = sorted(n for n in names - OUR_TABLES if not n.startswith("sqlite_"))
        if foreign:
            raise UserError(
                f"--db {self.path} is not a DiffTetris registry (it has tables: "
                f"{', '.join(foreign[:5])}); pass another --db path"
            )
        if not create and "runs" not in names:
            raise UserError(f"registry {self.path} is empty (no runs recorded); run an eval "
                            "first")

    def _retry(self, fn: Callable[[], Any]) -> Any:
        """``fn()``, again after a short pause while the database stays locked."""
        for attempt in range(LOCK_RETRIES + 1):
            try:
                return fn()
            except sqlite3.OperationalError as exc:
                if "locked" not in str(exc) and "busy" not in str(exc):
                    raise
                if attempt == LOCK_RETRIES:
                    raise UserError(f"registry {self.path} stayed locked by another process "
                                    f"for over {LOCK_RETRIES * BUSY_TIMEOUT_S / 60:.0f} "
                                    "minutes; try again later") from None
                time.sleep(0.05 * (attempt + 1))
        return None

    def _write(self, fn: Callable[[], Any]) -> Any:
        """Run ``fn`` in one ``BEGIN IMMEDIATE`` transaction (retried whole when locked).

        sqlite-utils' own ``atomic()`` blocks inside ``fn`` become savepoints.
        """
        conn = self.db.conn

        def transaction():
            conn.execute("BEGIN IMMEDIATE")
            try:
                out = fn()
                conn.execute("COMMIT")
            except BaseException:
                if conn.in_transaction:
                    conn.rollback()
                raise
            return out

        if conn.in_transaction:  # a caller's transaction already holds the lock
            return fn()
        return self._retry(transaction)

    def close(self) -> None:
        """Close the connection (uncommitted work is rolled back; closing twice is fine)."""
        self.db.conn.close()

    def __enter__(self) -> Registry:
        return self

    def __exit__(self, *exc_info: object) -> None:
        self.close()

    # ------------------------------------------------------------------ runs
    def start_run(self, command: str, config: dict[str, Any], label: str | None = None,
                  hash_config: dict[str, Any] | None = None) -> str:
        run_id = new_run_id(command)
        row = {
            "run_id": run_id, "command": command, "label": label,
            "config": canonical_json(config),
            "config_hash": config_hash(hash_config if hash_config is not None else config),
            "version": __version__, "git_commit": git_commit(), "status": "running",
            "started_at": utc_now(), "finished_at": None, "error": None,
        }
        self._write(lambda: self.db["runs"].insert(row))
        return run_id

    def set_status(self, run_id: str, status: str, error: str | None = None) -> None:
        finished = None if status == "running" else utc_now()
        self._write(lambda: self.db.execute(
            "UPDATE runs SET status = ?, finished_at = ?, error = ? WHERE run_id = ?",
            [status, finished, error, run_id]))

    def claim_run(self, run_id: str) -> dict[str, Any] | None:
        """Record that this process plays ``run_id``; refuse if a live process already does.

        The claim is a row of ``difftetris_meta`` (key ``owner:RUN_ID``), checked and
        written in one transaction, so two resumes of one run cannot both start. A claim
        left by a killed process is taken over. Returns the previous owner when it runs on
        another host (liveness unknown there) for the caller to warn about, else None.
        """
        key = f"owner:{run_id}"
        me = owner_token()

        def claim():
            row = self.db.execute("SELECT value FROM difftetris_meta WHERE key = ?",
                                  [key]).fetchone()
            previous = None
            if row is not None:
                try:
                    previous = json.loads(row[0])
                except (TypeError, ValueError):
                    previous = None
            if previous is not None and previous != me:
                alive = owner_alive(previous)
                if alive:
                    raise UserError(f"run {run_id} is being played right now by process "
                                    f"{previous.get('pid')}; wait for it to finish or stop it "
                                    "before resuming")
                if alive is False:
                    previous = None
            self.db.execute("INSERT OR REPLACE INTO difftetris_meta (key, value) VALUES (?, ?)",
                            [key, canonical_json(me)])
            return previous

        return self._write(claim)

    def release_run(self, run_id: str) -> None:
        """Drop this process's claim on ``run_id`` (see ``claim_run``)."""
        self._write(lambda: self.db.execute(
            "DELETE FROM difftetris_meta WHERE key = ? AND value = ?",
            [f"owner:{run_id}", canonical_json(owner_token())]))

    def get_run(self, run_id: str) -> dict[str, Any] | None:
        rows = list(self.db.query("SELECT * FROM runs WHERE run_id = ?", [run_id]))
        return rows[0] if rows else None

    def runs(self, command: str | None = None) -> list[dict[str, Any]]:
        if command is None:
            return list(self.db.query("SELECT * FROM runs ORDER BY started_at, rowid"))
        return list(self.db.query(
            "SELECT * FROM runs WHERE command = ? ORDER BY started_at, rowid", [command]))

    # ------------------------------------------------------------------ artifacts / metrics
    def add_artifact(self, path: str | os.PathLike, kind: str, run_id: str | None,
                     meta: dict[str, Any] | None = None) -> str:
        """Record the file at ``path`` as an artifact of ``run_id``; its sha256.

        Idempotent per (run, path, sha256): recording the same bytes at the same place for
        the same run again (a retried or repeated call) adds no second row. Another run that
        writes the path (``make`` remaking a dataset) is another row, with its own bytes."""
        digest = sha256_file(path)
        row = {"path": str(Path(path).resolve()), "sha256": digest, "kind": kind,
               "run_id": run_id, "meta": canonical_json(meta or {}), "created_at": utc_now()}

        def record() -> None:
            seen = self.db.execute(
                "SELECT 1 FROM artifacts WHERE run_id IS ? AND path = ? AND sha256 = ?",
                [run_id, row["path"], digest]).fetchone()
            if seen is None:
                self.db["artifacts"].insert(row)

        self._write(record)
        return digest

    def add_metrics(self, run_id: str, step: int, values: dict[str, float]) -> None:
        rows = [{"run_id": run_id, "step": int(step), "key": k, "value": float(v)}
                for k, v in values.items()]
        self._write(lambda: self.db["metrics"].insert_all(rows))

    # ------------------------------------------------------------------ episodes
    def finished_episodes(self, run_id: str) -> set[int]:
        return {r["episode"] for r in self.db.query(
            "SELECT episode FROM episodes WHERE run_id = ?", [run_id])}

    def discard_partial(self, run_id: str) -> int:
        """Delete decisions of episodes that have no episodes row (never finished)."""
        cur = self._write(lambda: self.db.execute(
            "DELETE FROM decisions WHERE run_id = ? AND episode NOT IN "
            "(SELECT episode FROM episodes WHERE run_id = ?)", [run_id, run_id]))
        return cur.rowcount

    def write_decisions(self, decision_rows: Iterable[dict]) -> None:
        """Decisions of an episode still being played (one transaction).

        They have no ``episodes`` row yet: readers of finished episodes join on it, and
        ``discard_partial`` removes them if the episode never finishes.
        """
        rows = list(decision_rows)

        def write():
            self._add_decision_columns()
            self.db["decisions"].insert_all(rows, batch_size=500, replace=True)

        if rows:
            self._write(write)

    def write_episode(self, episode_row: dict[str, Any], decision_rows: Iterable[dict],
                      already_written: int = 0) -> None:
        """One transaction: the episode's decisions and its episodes row.

        ``decision_rows`` are all of the episode's decisions; the first
        ``already_written`` of them were written by ``write_decisions`` while it played.
        If the registry no longer holds exactly those (another process discarded them),
        every decision of the episode is written again, so the episode is whole.
        """
        decision_rows = list(decision_rows)
        key = [episode_row["run_id"], episode_row["episode"]]

        def write():
            self._add_decision_columns()
            start = 0
            if already_written:
                have = self.db.execute(
                    "SELECT COUNT(*) FROM decisions WHERE run_id = ? AND episode = ?",
                    key).fetchone()[0]
                if have == already_written:
                    start = already_written
                else:
                    self.db.execute("DELETE FROM decisions WHERE run_id = ? AND episode = ?",
                                    key)
            self.db["decisions"].insert_all(decision_rows[start:], batch_size=500)
            self.db["episodes"].insert(episode_row)

        self._write(write)
