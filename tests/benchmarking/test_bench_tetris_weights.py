"""``bench --tetris-weights``: the bench times a ``--rerank score`` planner by another
``tetris`` evaluation, as ``eval --tetris-weights`` plays it.

* the record names the option and the file's sha256, and the decisions differ from the
  shipped evaluation's (another digest), while the shipped one's digest is the same
  before and after (the process' evaluation is restored);
* without the option a bench plays the shipped evaluation, whatever an earlier run in the
  process left;
* the option is refused, one line and exit 2, without ``--rerank score`` and for a
  missing file.
"""

from __future__ import annotations

import json

from helpers import run_cli

from difftetris_cli.game.expert import tetris_params, tetris_weights_file, use_tetris_weights
from difftetris_cli.weights import sha256

BENCH = ["bench", "--denoiser", "tetris", "--K", "8", "--H", "2", "--rerank", "score",
         "--tail", "expectimax", "--decisions", "6", "--no-sequential", "--json"]


def bench(capsys, *extra):
    code, out, err = run_cli([*BENCH, *extra], capsys)
    assert code == 0, err
    return json.loads(out.strip().splitlines()[-1])


def test_the_record_names_the_evaluation_and_plays_by_it(capsys):
    shipped = tetris_params()
    plain = bench(capsys)
    surface = bench(capsys, "--tetris-weights", "surface")
    again = bench(capsys)
    assert plain["tetris_weights"] is None and plain["teacher_sha256"] is None
    assert surface["tetris_weights"] == "surface"
    assert surface["teacher_sha256"] == sha256(tetris_weights_file("surface"))
    assert surface["decisions_digest"] != plain["decisions_digest"]
    assert again["decisions_digest"] == plain["decisions_digest"]
    assert tetris_params() == shipped


def test_a_bench_without_the_option_plays_the_shipped_evaluation(capsys):
    """Whatever an earlier run in the process left (an in-process eval with
    ``--tetris-weights`` leaves its evaluation set), a bench without the option plays the
    shipped one, as an eval without it does."""
    plain = bench(capsys)
    use_tetris_weights("surface")
    try:
        after = bench(capsys)
    finally:
        use_tetris_weights(None)
    assert after["decisions_digest"] == plain["decisions_digest"]


def test_the_option_is_refused_where_it_cannot_play(capsys, tmp_path):
    for extra, word in ((["--rerank", "heuristic", "--tail", "survival", "--tetris-weights",
                          "surface"], "--tetris-weights"),
                        (["--tetris-weights", str(tmp_path / "none.json")], "does not exist")):
        code, _, err = run_cli([*BENCH, *extra], capsys)
        lines = err.strip().splitlines()
        assert code == 2 and len(lines) == 1 and word in lines[0], err
