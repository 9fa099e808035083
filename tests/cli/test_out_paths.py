"""A file to write that cannot be written is refused in one line naming the option it was
given with (``--out``, ``--gif``, ``--html``), before the registry is opened."""

from __future__ import annotations

import pytest
from helpers import run_cli


@pytest.mark.parametrize("option", ["--gif", "--html"])
def test_show_names_the_option_it_was_given(tmp_path, capsys, option):
    db = tmp_path / "none.db"  # never opened: the path is checked first
    missing = tmp_path / "no-such-folder" / "episode"
    code, _, err = run_cli(["show", "eval-x", "--episode", "0", option, missing, "--db", db],
                           capsys)
    assert code == 2
    assert err.strip() == (f"Error: {option} {missing}: folder {missing.parent} does not exist "
                           "(create it first)")
    code, _, err = run_cli(["show", "eval-x", "--episode", "0", option, tmp_path, "--db", db],
                           capsys)
    assert code == 2
    assert err.strip() == f"Error: {option} {tmp_path} is a directory; give a file path"
    assert "--out" not in err and not db.exists()


def test_report_still_says_out(tmp_path, capsys):
    code, _, err = run_cli(["report", "--out", tmp_path, "--db", tmp_path / "none.db"], capsys)
    assert code == 2 and err.strip() == f"Error: --out {tmp_path} is a directory; give a file path"
