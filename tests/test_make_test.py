"""``make test`` where the replay page's browser cannot be installed (no chromium, not
root): the browser tests are named as skipped, with the reason, in one line after pytest's
summary, and pytest's exit status is kept. pytest itself is replaced by ``echo``."""

from __future__ import annotations

import os
import shutil
import subprocess

import pytest
from helpers import ROOT

pytestmark = pytest.mark.skipif(
    shutil.which("make") is None or not (ROOT / ".venv" / ".installed").exists(),
    reason="needs make and the installed .venv")


def make_test(tmp_path, pytest_command: str) -> subprocess.CompletedProcess:
    fake = tmp_path / "bin"
    fake.mkdir(exist_ok=True)
    (fake / "id").write_text("#!/bin/sh\necho 1000\n")  # not root: no apt-get install
    (fake / "id").chmod(0o755)
    env = {k: v for k, v in os.environ.items()
           if k not in ("DIFFTETRIS_REQUIRE_BROWSER", "DIFFTETRIS_CHROMIUM", "MAKEFLAGS")}
    env["PATH"] = f"{fake}:{env['PATH']}"
    return subprocess.run(
        ["make", "--no-print-directory", "-C", str(ROOT), "test", f"PYTEST={pytest_command}",
         f"CHROMIUM={tmp_path / 'no-chromium'}", f"BROWSER_LOG={tmp_path / 'deps.log'}"],
        capture_output=True, text=True, timeout=300, env=env)


@pytest.mark.parametrize("status", [0, 1])
def test_one_line_names_the_skipped_browser_tests_and_why(tmp_path, status):
    out = make_test(tmp_path, f"sh -c 'echo 9 passed in 0.1s; exit {status}'")
    assert out.returncode == (0 if status == 0 else 2), out.stderr  # make: 2 on failure
    lines = out.stdout.splitlines()
    assert lines[0].startswith("make test: installing the replay page's browser")
    assert lines[1] == "9 passed in 0.1s"
    (skip,) = lines[2:]
    assert skip.startswith("make test: skipped the replay page's browser tests (")
    assert "tests/analysis/test_replay_browser.py" in skip
    assert f"no chromium at {tmp_path / 'no-chromium'}" in skip or "playwright" in skip
    assert "no apt-get as root" in skip
