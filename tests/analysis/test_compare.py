"""``difftetris compare`` against figures computed by hand.

The registry is built row by row (Registry API) from the literal episodes below; each
expected figure is recomputed here with plain loops (mean, wins, an exact Wilcoxon
signed-rank enumeration, a hand bootstrap) or with scipy called directly.
"""

from __future__ import annotations

import ast
import itertools
import json
import math
import sqlite3
from pathlib import Path

import numpy as np
import pytest
from helpers import run_cli, snapshot
from scipy import stats

from difftetris_cli.analysis import compare as C
from difftetris_cli.errors import UserError
from difftetris_cli.runs.registry import Registry

# label -> list of runs in start order; a run: (config seed or None, status,
# {episode: (score, steps)})
ALPHA = {0: (30, 100), 1: (12, 110), 2: (50, 120), 3: (7, 130), 4: (21, 140), 5: (64, 150),
         6: (5, 160), 7: (40, 170), 8: (18, 180), 9: (9, 190)}
BETA = {0: (27, 100), 1: (20, 90), 2: (45, 120), 4: (15, 150), 5: (55, 150), 6: (16, 100),
        7: (41, 170), 8: (20, 200), 10: (3, 10), 11: (2, 20)}  # lacks 3 and 9; has 10, 11
RUNS: dict[str, list[tuple[int | None, str, dict[int, tuple[int, int]]]]] = {
    "alpha": [
        (0, "complete", {0: (1, 1), 1: (2, 2), 2: (3, 3)}),  # older, fewer episodes
        (0, "complete", ALPHA),                              # the one picked
        (0, "interrupted", {0: (99, 9), 1: (99, 9)}),        # later, fewer episodes
    ],
    "beta": [(0, "complete", BETA)],
    "alpha_copy": [(0, "complete", dict(ALPHA))],
    "tie": [(0, "complete", {0: (1, 1), 1: (1, 1)}), (0, "complete", {0: (2, 2), 1: (2, 2)})],
    "gamma": [(0, "complete", {i: (i, i) for i in range(3)}),
              (0, "interrupted", {i: (i, i) for i in range(5)})],
    "single": [(0, "complete", {0: (25, 100)})],
    "other_seed": [(1, "complete", {i: (i, i) for i in range(3)})],
    "disjoint": [(0, "complete", {50: (1, 1), 51: (2, 2), 52: (3, 3)})],
    "noseed": [(None, "complete", {0: (1, 1), 1: (2, 2)})],
}


def build_registry(path: Path) -> dict[str, list[str]]:
    """Write RUNS (and a non-eval run labelled 'trainer'); label -> run ids in order."""
    reg = Registry(path)
    ids: dict[str, list[str]] = {}
    for label, runs in RUNS.items():
        for seed, status, episodes in runs:
            config = {"planner": "diffusion", "label": label}
            if seed is not None:
                config["seed"] = seed
            run_id = reg.start_run("eval", config, label=label)
            ids.setdefault(label, []).append(run_id)
            for ep, (score, steps) in episodes.items():
                reg.write_episode({"run_id": run_id, "episode": ep,
                                   "seed": 0 if seed is None else seed, "score": score,
                                   "lines": 0, "steps": steps, "termination": "game_over"}, [])
            reg.set_status(run_id, status)
    ids["trainer"] = [reg.start_run("train-dqn", {"seed": 0}, label="trainer")]
    reg.close()
    return ids


@pytest.fixture(scope="module")
def reg_db(tmp_path_factory) -> tuple[Path, dict[str, list[str]]]:
    path = tmp_path_factory.mktemp("cmp") / "runs.db"
    return path, build_registry(path)


def compare_json(db: Path, capsys, *argv: str) -> dict:
    code, out, err = run_cli(["compare", "--db", db, *argv, "--format", "json"], capsys)
    assert code == 0, err
    return json.loads(out)


# ---------------------------------------------------------------------------- by hand
def hand_pairs(a: dict, b: dict, col: int) -> tuple[list[float], list[float]]:
    common = sorted(set(a) & set(b))
    return [a[e][col] for e in common], [b[e][col] for e in common]


def hand_exact_wilcoxon(diffs: list[float]) -> float:
    """Two-sided exact signed-rank p-value by enumerating every sign pattern.

    Only for differences with no zeros and distinct absolute values (ranks 1..n)."""
    n = len(diffs)
    order = sorted(range(n), key=lambda i: abs(diffs[i]))
    rank = {i: r + 1 for r, i in enumerate(order)}
    w = sum(rank[i] for i in range(n) if diffs[i] > 0)
    sums = [sum(r * s for r, s in zip(range(1, n + 1), signs, strict=True))
            for signs in itertools.product((0, 1), repeat=n)]
    low = sum(s <= w for s in sums) / len(sums)
    high = sum(s >= w for s in sums) / len(sums)
    return min(1.0, 2 * min(low, high))


def hand_bootstrap(diffs: list[float], seed: int, resamples: int = 10_000):
    rng = np.random.default_rng(seed)
    n = len(diffs)
    means = sorted(sum(diffs[i] for i in rng.integers(0, n, size=n)) / n
                   for _ in range(resamples))
    return np.percentile(means, 2.5), np.percentile(means, 97.5)


def scipy_direct_ci(diffs: list[float]) -> tuple[float, float]:
    res = stats.bootstrap((np.array(diffs, dtype=float),), np.mean, n_resamples=10_000,
                          method="percentile", confidence_level=0.95,
                          rng=np.random.default_rng(0))
    return float(res.confidence_interval.low), float(res.confidence_interval.high)


# ---------------------------------------------------------------------------- figures
def test_score_figures_against_hand(reg_db, capsys):
    db, ids = reg_db
    got = compare_json(db, capsys, "--label", "alpha", "--label", "beta")
    a, b = hand_pairs(ALPHA, BETA, 0)
    diffs = [x - y for x, y in zip(a, b, strict=True)]
    assert len(diffs) == 8 and 0 not in diffs and len({abs(d) for d in diffs}) == 8
    assert set(C.RESULT_KEYS) <= set(got) and {
        "n_pairs", "mean_a", "mean_b", "mean_diff", "ci_low", "ci_high", "p_value",
        "a_wins"} <= set(got)
    assert got["run_a"] == ids["alpha"][1] and got["run_b"] == ids["beta"][0]
    assert (got["label_a"], got["label_b"], got["metric"], got["seed"]) == (
        "alpha", "beta", "score", 0)
    assert (got["episodes_a"], got["episodes_b"], got["n_pairs"]) == (10, 10, 8)
    assert got["mean_a"] == pytest.approx(sum(a) / 8)
    assert got["mean_b"] == pytest.approx(sum(b) / 8)
    assert got["mean_diff"] == pytest.approx(sum(diffs) / 8) == pytest.approx(0.125)
    assert got["a_wins"] == pytest.approx(sum(d > 0 for d in diffs) / 8)
    assert got["ties"] == 0 and got["b_wins"] == pytest.approx(sum(d < 0 for d in diffs) / 8)
    assert got["p_value"] == pytest.approx(hand_exact_wilcoxon(diffs), abs=1e-12)
    assert got["p_value"] == pytest.approx(stats.wilcoxon(diffs).pvalue, abs=1e-12)
    assert got["ci_low"] <= got["mean_diff"] <= got["ci_high"]
    assert (got["ci_low"], got["ci_high"]) == pytest.approx(scipy_direct_ci(diffs), abs=1e-12)
    lo, hi = hand_bootstrap(diffs, seed=12345)  # another stream: Monte Carlo agreement only
    width = hi - lo
    assert abs(got["ci_low"] - lo) < 0.1 * width and abs(got["ci_high"] - hi) < 0.1 * width
    assert got["ci_method"] == "percentile" and got["ci_level"] == 0.95


def test_steps_metric_with_ties_and_zeros(reg_db, capsys):
    db, _ = reg_db
    got = compare_json(db, capsys, "--label", "alpha", "--label", "beta", "--metric", "steps")
    a, b = hand_pairs(ALPHA, BETA, 1)
    diffs = [x - y for x, y in zip(a, b, strict=True)]
    assert 0 in diffs
    assert got["metric"] == "steps" and got["n_pairs"] == len(diffs)
    assert got["mean_diff"] == pytest.approx(sum(diffs) / len(diffs))
    assert got["a_wins"] == pytest.approx(sum(d > 0 for d in diffs) / len(diffs))
    assert got["ties"] == pytest.approx(sum(d == 0 for d in diffs) / len(diffs))
    assert got["a_wins"] + got["ties"] + got["b_wins"] == pytest.approx(1.0)
    assert got["p_value"] == pytest.approx(stats.wilcoxon(diffs).pvalue, abs=1e-12)
    assert got["ci_low"] <= got["mean_diff"] <= got["ci_high"]


def test_swapping_sides_negates(reg_db, capsys):
    db, _ = reg_db
    ab = compare_json(db, capsys, "--label", "alpha", "--label", "beta")
    ba = compare_json(db, capsys, "--label", "beta", "--label", "alpha")
    assert ba["mean_diff"] == pytest.approx(-ab["mean_diff"])
    assert ba["a_wins"] == pytest.approx(ab["b_wins"])
    assert ba["p_value"] == pytest.approx(ab["p_value"])


def test_reproducible_and_run_ids(reg_db, capsys):
    db, ids = reg_db
    first = run_cli(["compare", "--db", db, "--label", "alpha", "--label", "beta",
                     "--format", "json"], capsys)
    again = run_cli(["compare", "--db", db, "--label", "alpha", "--label", "beta",
                     "--format", "json"], capsys)
    by_id = run_cli(["compare", "--db", db, "--run", ids["alpha"][1], "--run", ids["beta"][0],
                     "--format", "json"], capsys)
    assert first[0] == 0 and first == again == by_id


def test_identical_runs_all_zero(reg_db, capsys):
    db, _ = reg_db
    got = compare_json(db, capsys, "--label", "alpha", "--label", "alpha_copy")
    assert got["n_pairs"] == 10 and got["mean_diff"] == 0
    assert got["p_value"] == 1.0
    assert got["ci_low"] == 0 and got["ci_high"] == 0
    assert got["ties"] == 1.0 and got["a_wins"] == 0


def test_single_pair_has_no_ci_or_p(reg_db, capsys):
    db, _ = reg_db
    got = compare_json(db, capsys, "--label", "single", "--label", "alpha")
    assert got["n_pairs"] == 1
    assert got["mean_diff"] == pytest.approx(25 - 30) and got["a_wins"] == 0
    assert got["ci_low"] is None and got["ci_high"] is None and got["p_value"] is None
    code, out, _ = run_cli(["compare", "--db", db, "--label", "single", "--label", "alpha"],
                           capsys)
    assert code == 0
    assert "| 1 | 25.00 | 30.00 | -5.00 | — | — | 0.0% | 0.0% |" in out
    assert "No confidence interval" in out and "No p-value" in out


def test_markdown_table(reg_db, capsys):
    db, ids = reg_db
    got = compare_json(db, capsys, "--label", "alpha", "--label", "beta")
    code, out, err = run_cli(["compare", "--db", db, "--label", "alpha", "--label", "beta"],
                             capsys)
    assert code == 0 and err == ""
    assert ids["alpha"][1] in out and ids["beta"][0] in out and "alpha" in out
    header = next(line for line in out.splitlines() if line.startswith("| pairs"))
    cols = [c.strip() for c in header.strip("|").split("|")]
    assert cols == ["pairs", "mean A", "mean B", "mean diff (A - B)",
                    "95% CI (paired bootstrap)", "Wilcoxon p", "A wins", "ties"]
    row = out.splitlines()[out.splitlines().index(header) + 2]
    cells = [c.strip() for c in row.strip("|").split("|")]
    assert cells == [
        "8", f"{got['mean_a']:.2f}", f"{got['mean_b']:.2f}", f"{got['mean_diff']:.2f}",
        f"[{got['ci_low']:.2f}, {got['ci_high']:.2f}]", f"{got['p_value']:.4g}", "50.0%",
        "0.0%"]
    assert "A has 10, B has 10" in out  # the unpaired episodes are mentioned


# ---------------------------------------------------------------------------- selection
def test_label_resolution(reg_db):
    db, ids = reg_db
    reg = Registry(db, create=False)
    try:
        assert C.resolve_label(reg, "alpha")["run_id"] == ids["alpha"][1]  # most episodes
        assert C.resolve_label(reg, "tie")["run_id"] == ids["tie"][1]  # tie: latest
        assert C.resolve_label(reg, "gamma")["run_id"] == ids["gamma"][1]  # any status
        assert C.run_seed(reg, C.resolve_label(reg, "noseed")) == 0  # from episodes.seed
        assert C.run_seed(reg, C.resolve_label(reg, "other_seed")) == 1
    finally:
        reg.close()


def test_a_run_is_named_by_its_id_or_its_label(reg_db):
    db, ids = reg_db
    reg = Registry(db, create=False)
    try:
        # an id names that run, even where its label would resolve to another
        assert C.resolve_run(reg, ids["alpha"][0])["run_id"] == ids["alpha"][0]
        assert C.resolve_label(reg, "alpha")["run_id"] == ids["alpha"][1]
        assert C.resolve_run(reg, "alpha")["run_id"] == ids["alpha"][1]
        with pytest.raises(UserError, match="no eval run labelled 'eval-nope'"):
            C.resolve_run(reg, "eval-nope")
        with pytest.raises(UserError, match="no eval run labelled"):  # not an eval run
            C.resolve_run(reg, ids["trainer"][0])
    finally:
        reg.close()


def test_paired_stats_direct():
    got = C.paired_stats([3.0, 1.0, 4.0, 1.0, 5.0], [2.0, 1.0, 1.0, 3.0, 5.0])
    assert set(got) == set(C.STAT_KEYS)
    assert got["mean_diff"] == pytest.approx(0.4) and got["a_wins"] == pytest.approx(0.4)
    assert got["ties"] == pytest.approx(0.4)
    assert got["p_value"] == pytest.approx(stats.wilcoxon([1.0, 0, 3.0, -2.0, 0]).pvalue)
    with pytest.raises(ValueError):
        C.paired_stats([1.0], [1.0, 2.0])


def test_compare_module_does_not_import_cli():
    src = Path(C.__file__).read_text()
    for node in ast.walk(ast.parse(src)):
        if isinstance(node, ast.ImportFrom):
            assert "cli" not in (node.module or "").split("."), node.module
        elif isinstance(node, ast.Import):
            assert all(".cli" not in a.name for a in node.names)


def test_help(capsys):
    code, out, _ = run_cli(["compare", "--help"], capsys)
    assert code == 0 and "--metric" in out and "--label" in out


# ---------------------------------------------------------------------------- refusals
def _refused(capsys, argv, folder: Path, needle: str) -> str:
    before = snapshot(folder)
    code, out, err = run_cli(argv, capsys)
    assert code == 2, (code, out, err)
    assert out == ""
    assert err.startswith("Error: ") and err.count("\n") == 1, err
    assert "Traceback" not in err
    assert needle in err, err
    assert snapshot(folder) == before
    return err


@pytest.mark.parametrize("args, needle", [
    (["--label", "alpha"], "exactly two runs"),
    (["--label", "alpha", "--label", "beta", "--label", "gamma"], "exactly two runs"),
    ([], "exactly two runs"),
    (["--run", "x"], "give --run twice"),
    (["--label", "alpha", "--run", "x"], "not both"),
    (["--label", "alpha", "--label", "alpha"], "same run"),
    (["--label", "alpha", "--label", "nope"], "'nope'"),
    (["--label", "alpha", "--label", "trainer"], "'trainer'"),
    (["--label", "alpha", "--label", "beta", "--metric", "height"], "--metric"),
    (["--label", "alpha", "--label", "beta", "--format", "csv"], "--format"),
    (["--label", "alpha", "--label", "other_seed"], "different seeds"),
    (["--label", "alpha", "--label", "disjoint"], "no finished episode in common"),
    (["--run", "eval-nope", "--run", "eval-nope2"], "eval-nope"),
])
def test_refusals(reg_db, capsys, args, needle):
    db, _ = reg_db
    _refused(capsys, ["compare", "--db", db, *args], db.parent, needle)


def test_unknown_label_lists_known(reg_db, capsys):
    db, _ = reg_db
    err = _refused(capsys, ["compare", "--db", db, "--label", "alpha", "--label", "nope"],
                   db.parent, "'nope'")
    assert "'alpha'" in err and "'beta'" in err and "in all)" in err
    assert "'trainer'" not in err  # only eval runs' labels


def test_non_eval_run_id_refused(reg_db, capsys):
    db, ids = reg_db
    _refused(capsys, ["compare", "--db", db, "--run", ids["alpha"][1], "--run",
                      ids["trainer"][0]], db.parent, "not an eval run")


def test_missing_foreign_and_bad_dbs(tmp_path, capsys):
    missing = tmp_path / "missing.db"
    _refused(capsys, ["compare", "--db", missing, "--label", "a", "--label", "b"], tmp_path,
             "does not exist")
    assert not missing.exists()
    foreign = tmp_path / "foreign.db"
    conn = sqlite3.connect(foreign)
    conn.execute("CREATE TABLE customers (id INTEGER)")
    conn.commit()
    conn.close()
    _refused(capsys, ["compare", "--db", foreign, "--label", "a", "--label", "b"], tmp_path,
             "not a DiffTetris registry")
    text = tmp_path / "notes.db"
    text.write_text("hello, not sqlite\n" * 4)
    _refused(capsys, ["compare", "--db", text, "--label", "a", "--label", "b"], tmp_path,
             "not an SQLite database")


def test_nan_free_json(reg_db, capsys):
    db, _ = reg_db
    code, out, _ = run_cli(["compare", "--db", db, "--label", "single", "--label", "alpha",
                            "--format", "json"], capsys)
    assert code == 0 and "NaN" not in out
    assert all(v is None or not isinstance(v, float) or math.isfinite(v)
               for v in json.loads(out).values())
