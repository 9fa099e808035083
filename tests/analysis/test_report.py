"""report / regret / show / figures against figures computed by hand.

The registry is built row by row from the literal data below; every expected
value is recomputed here with plain Python loops (no code shared with analysis/).
"""

from __future__ import annotations

import io
import json
import math
import re

import numpy as np
import pandas as pd
import pytest
from helpers import ROOT

from difftetris_cli.analysis import formats as FM
from difftetris_cli.analysis import statistics as ST
from difftetris_cli.analysis import table as TB
from difftetris_cli.cli import main
from difftetris_cli.game import engine as T
from difftetris_cli.runs.registry import Registry

NINF = -math.inf


def diffusion_cfg(constraint: str, rerank: str, H: int, K: int, label: str | None) -> dict:
    return {"planner": "diffusion", "constraint": constraint, "rerank": rerank, "H": H, "K": K,
            "S": 8, "tau": 1.0, "alpha": 0.05, "episodes": 0, "seed": 0, "max_steps": 2000,
            "label": label}


# A decision: (rollout scores, chosen index, latency ms, masked fraction, critic values|None)
# An episode: (score, steps, termination, [decisions])
RUNS = {
    "heur_old": dict(label="Mask + Heur", status="complete",
                     config=diffusion_cfg("mask", "heuristic", 8, 4, "Mask + Heur"),
                     episodes=[(100, 1, "max_steps", [([1.0, 2.0, 0.5, 0.0], 1, 5.0, 0.1, None)])]),
    "heur": dict(label="Mask + Heur", status="complete",
                 config=diffusion_cfg("mask", "heuristic", 8, 4, "Mask + Heur"),
                 episodes=[
                     (0, 3, "game_over", [
                         ([1.0, 3.0, NINF, 2.0], 1, 10.0, 0.25, None),
                         ([0.5, NINF, NINF, -1.0], 3, 12.0, 0.50, None),   # regret 1.5
                         ([-5.0, -2.0, -3.0, -4.0], 1, 8.0, 0.0, None),
                     ]),
                     (7, 5, "game_over", [
                         ([2.0, 2.0, 2.0, 2.0], 2, 20.0, 0.10, None),
                         ([NINF, 4.0, 1.0, 0.0], 3, 30.0, 0.20, None),      # regret 4
                         ([0.0, 11.5, 0.0, 0.0], 0, 25.0, 0.30, None),      # regret 11.5
                         ([1.0, 1.0, NINF, NINF], 0, 15.0, 0.60, None),
                         ([3.0, 2.0, 1.0, 0.0], 0, 10.0, 0.40, None),
                     ]),
                     (2, 2, "game_over", [
                         ([0.0, 0.0, 0.0, 0.0], 0, 40.0, 0.05, None),
                         ([9.0, NINF, 7.0, NINF], 2, 50.0, 0.70, None),     # regret 2
                     ]),
                 ]),
    "heur_unfinished": dict(label="Mask + Heur", status="interrupted",
                            config=diffusion_cfg("mask", "heuristic", 8, 4, "Mask + Heur"),
                            episodes=[(999, 1, "max_steps",
                                       [([1.0, 2.0, 3.0, 4.0], 3, 1.0, 0.0, None)])]),
    "dqn": dict(label="Mask + DQN (H=8)", status="complete",
                config=diffusion_cfg("mask", "dqn", 8, 5, "Mask + DQN (H=8)"),
                episodes=[
                    (0, 2, "game_over", [
                        ([5.0, 1.0, 3.0, NINF, 2.0], 1, 100.0, 0.40, [0.1, 0.9, 0.5, NINF, 0.2]),
                        ([1.0, 2.0, 3.0, 4.0, 5.0], 0, 110.0, 0.30, [5.0, 4.0, 3.0, 2.0, 1.0]),
                    ]),
                    (0, 3, "game_over", [
                        ([20.0, 0.0, NINF, NINF, NINF], 1, 90.0, 0.80, [0.0, 1.0, NINF, NINF,
                                                                         NINF]),  # < 3 usable
                        ([1.0, 2.0, 2.0, 3.0, 0.0], 4, 95.0, 0.20, [1.0, 1.0, 1.0, 1.0, 1.0]),
                        ([4.0, 4.0, 1.0, 2.0, 3.0], 2, 105.0, 0.10, [1.0, 2.0, 2.0, 0.5, NINF]),
                    ]),
                    (3, 4, "game_over", [
                        ([0.0, 15.0, 5.0, 10.0, NINF], 0, 120.0, 0.50, [9.0, 1.0, 3.0, 2.0, NINF]),
                        ([2.0, 2.0, 2.0, 2.0, 2.0], 3, 80.0, 0.0, [1.0, 2.0, 3.0, 4.0, 5.0]),
                        ([6.0, 1.0, NINF, 3.0, 2.0], 0, 85.0, 0.20, [4.0, 1.0, 0.0, 3.0, 3.0]),
                        ([3.0, 0.0, 1.0, 2.0, 0.5], 1, 100.0, 0.25, None),
                    ]),
                    (0, 1, "game_over", [
                        ([0.0, 12.0, 1.0, 2.0, 3.0], 0, 130.0, 0.60, [3.0, 2.0, 1.0, 0.0, NINF]),
                    ]),
                    (60, 2, "max_steps", [
                        ([1.0, 1.0, 1.0, 1.0, 1.0], 0, 75.0, 0.0, [1.0, 2.0, 2.0, 2.0, 5.0]),
                        ([8.0, 9.0, 7.0, 6.0, 5.0], 1, 70.0, 0.30, [0.0, 1.0, 0.0, 0.0, 0.0]),
                    ]),
                ]),
    "nomask": dict(label="No Mask + Heur", status="complete",
                   config=diffusion_cfg("none", "heuristic", 8, 3, "No Mask + Heur"),
                   episodes=[(5, 3, "infeasible_action", [
                       ([1.0, 0.0, -1.0], 0, 3.0, 0.0, None),
                       ([NINF, 2.0, 2.0], 1, 4.0, 0.0, None),
                       ([0.0, 0.0, 0.0], 2, 5.0, 0.0, None),
                   ])]),
    "expert": dict(label=None, status="complete",
                   config={"planner": "expert", "constraint": "mask", "rerank": "heuristic",
                           "H": 4, "K": 64, "label": None},
                   episodes=[(2, 2, "max_steps", [
                       ([float(i % 7) if i % 3 else NINF for i in range(40)], 5, 1.0, 1 / 3, None),
                       ([float(-i) for i in range(40)], 0, 2.0, 0.0, None),
                   ])]),
}
DEFAULT_ORDER = ("No Mask + Heur", "Mask + Heur", "Mask + DQN (H=8)", None)


def hand_regret(rollout: list[float], chosen: int) -> float:
    finite = [v for v in rollout if v != NINF]
    return max(finite) - rollout[chosen]


def build_registry(path) -> dict[str, str]:
    """Insert RUNS; boards and pieces come from real games (first feasible action)."""
    reg = Registry(path)
    ids = {}
    for key, spec in RUNS.items():
        run_id = reg.start_run("eval", spec["config"], label=spec["label"])
        ids[key] = run_id
        for ep, (score, steps, term, decs) in enumerate(spec["episodes"]):
            game = T.TetrisGame(0, ep, 2000)
            rows = []
            for step, (rollout, chosen, ms, mf, critic) in enumerate(decs):
                board = T.pack_board_bytes(game.board)
                piece, nxt = game.piece, game.next_piece
                action = int(np.flatnonzero(game.valid_actions())[0])
                result = game.step(action)
                assert not game.done
                rows.append({
                    "run_id": run_id, "episode": ep, "step": step, "piece": piece,
                    "next_piece": nxt, "board": board, "action": action, "chosen": chosen,
                    "n_usable": sum(v != NINF for v in rollout), "masked_fraction": mf,
                    "rollout_scores": np.array(rollout, dtype="<f4").tobytes(),
                    "dqn_values": None if critic is None
                    else np.array(critic, dtype="<f4").tobytes(),
                    "regret": hand_regret(rollout, chosen), "latency_ms": ms,
                    "lines": result.lines, "points": result.points,
                })
            reg.write_episode({"run_id": run_id, "episode": ep, "seed": 0, "score": score,
                               "lines": 0, "steps": steps, "termination": term}, rows)
        reg.set_status(run_id, spec["status"])
    reg.add_artifact(path, "dataset", None)  # any file will do
    ids["train"] = reg.start_run("train-dqn", {"x": 1})
    reg.close()
    return ids


@pytest.fixture(scope="module")
def db(tmp_path_factory):
    path = tmp_path_factory.mktemp("reg") / "runs.db"
    ids = build_registry(path)
    return str(path), ids


def run_cli(capsys, *argv) -> tuple[int, str, str]:
    code = 0
    try:
        main(list(argv))
    except SystemExit as exc:
        code = exc.code
    cap = capsys.readouterr()
    return code, cap.out, cap.err


# ---------------------------------------------------------------------------- by hand
def h_mean(xs):
    return sum(xs) / len(xs)


def h_quantile(xs, q):
    s = sorted(xs)
    pos = q * (len(s) - 1)
    lo = int(math.floor(pos))
    hi = min(lo + 1, len(s) - 1)
    return s[lo] + (pos - lo) * (s[hi] - s[lo])


def h_bootstrap(scores, resamples=10_000, seed=0):
    rng = np.random.default_rng(seed)
    means = []
    for _ in range(resamples):
        idx = rng.integers(0, len(scores), size=len(scores))
        means.append(sum(scores[i] for i in idx) / len(scores))
    return h_quantile(means, 0.025), h_quantile(means, 0.975)


def h_iqm(scores):
    s = sorted(scores)
    cut = len(s) // 4
    middle = s[cut:len(s) - cut]
    return sum(middle) / len(middle)


def h_ranks(xs):
    return [1 + sum(y < x for y in xs) + (sum(y == x for y in xs) - 1) / 2 for x in xs]


def h_spearman(a, b):
    pairs = [(x, y) for x, y in zip(a, b, strict=True) if x != NINF and y != NINF]
    if len(pairs) < 3:
        return None
    ra, rb = h_ranks([p[0] for p in pairs]), h_ranks([p[1] for p in pairs])
    ma, mb = h_mean(ra), h_mean(rb)
    sa = sum((x - ma) ** 2 for x in ra)
    sb = sum((y - mb) ** 2 for y in rb)
    if sa == 0 or sb == 0:
        return None
    return sum((x - ma) * (y - mb) for x, y in zip(ra, rb, strict=True)) / math.sqrt(sa * sb)


def hand_row(key: str) -> dict:
    spec = RUNS[key]
    scores = [e[0] for e in spec["episodes"]]
    steps = [e[1] for e in spec["episodes"]]
    decs = [d for e in spec["episodes"] for d in e[3]]
    regrets = [hand_regret(d[0], d[1]) for d in decs]
    ms = h_mean([d[2] for d in decs])
    mean = h_mean(scores)
    lo, hi = h_bootstrap(scores)
    return {
        "episodes": len(scores), "mean": mean, "median": float(np.median(scores)),
        "steps": h_mean(steps), "pct_pos": 100 * sum(s > 0 for s in scores) / len(scores),
        "ms_per_decision": ms, "mask_pct": 100 * h_mean([d[3] for d in decs]),
        "regret_mean": h_mean(regrets), "regret_p90": h_quantile(regrets, 0.9),
        "regret_gt10_pct": 100 * sum(r > 10 for r in regrets) / len(regrets),
        "lat_norm": 1000 * mean / ms, "ci_low": lo, "ci_high": hi, "iqm": h_iqm(scores),
    }


def hand_regret_row(key: str) -> dict:
    spec = RUNS[key]
    regrets, quart = [], []
    rhos = []
    for _score, _steps, _term, decs in spec["episodes"]:
        for t, d in enumerate(decs):
            regrets.append(hand_regret(d[0], d[1]))
            quart.append(min(3, (4 * t) // len(decs)))
            if d[4] is not None:
                rho = h_spearman(d[4], d[0])
                if rho is not None:
                    rhos.append(rho)
    out = {
        "decisions": len(regrets), "mean": h_mean(regrets), "p50": h_quantile(regrets, 0.5),
        "p90": h_quantile(regrets, 0.9), "p99": h_quantile(regrets, 0.99), "max": max(regrets),
        "pct_gt0": 100 * sum(r > 0 for r in regrets) / len(regrets),
        "pct_gt10": 100 * sum(r > 10 for r in regrets) / len(regrets),
        "spearman_decisions": len(rhos),
        "spearman_mean": h_mean(rhos) if rhos else None,
    }
    for q in range(4):
        inq = [r for r, qq in zip(regrets, quart, strict=True) if qq == q]
        out[f"q{q + 1}_mean"] = h_mean(inq) if inq else None
    return out


def assert_close(got: dict, want: dict) -> None:
    for k, v in want.items():
        if v is None:
            assert got[k] is None, k
        else:
            assert got[k] == pytest.approx(v, rel=1e-6, abs=1e-6), k


# ---------------------------------------------------------------------------- report
def test_report_json_matches_hand(db, capsys):
    path, ids = db
    code, out, err = run_cli(capsys, "report", "--db", path, "--format", "json")
    assert code == 0, err
    rows = json.loads(out)
    assert [r["label"] for r in rows] == list(DEFAULT_ORDER)
    by_id = {r["run_id"]: r for r in rows}
    assert ids["heur"] in by_id  # the latest complete run, not the old or the unfinished one
    assert ids["heur_old"] not in by_id and ids["heur_unfinished"] not in by_id
    for key in ("heur", "dqn", "nomask", "expert"):
        row = by_id[ids[key]]
        assert tuple(row) == TB.ROW_KEYS
        assert_close(row, hand_row(key))
    assert by_id[ids["dqn"]]["iqm"] == pytest.approx(1.0)  # (0, 0, 0) of (0, 0, 0, 3, 60)
    heur = by_id[ids["heur"]]
    assert (heur["constraint"], heur["rerank"], heur["H"], heur["K"]) == ("mask", "heuristic", 8, 4)
    single = by_id[ids["nomask"]]
    assert single["ci_low"] == single["ci_high"] == 5.0
    assert single["regret_mean"] == single["regret_p90"] == 0.0
    expert = by_id[ids["expert"]]
    assert (expert["constraint"], expert["rerank"], expert["H"], expert["K"]) == \
        (None, "expert", None, 40)


def test_report_selection(db, capsys):
    path, ids = db
    code, out, _ = run_cli(capsys, "report", "--db", path, "--format", "json", "--all")
    assert code == 0
    got = [r["run_id"] for r in json.loads(out)]
    assert ids["heur_old"] in got and ids["heur_unfinished"] not in got and len(got) == 5
    code, out, _ = run_cli(capsys, "report", "--db", path, "--format", "json",
                           "--run", ids["heur_unfinished"], "--label", "Mask + DQN (H=8)")
    assert code == 0
    rows = json.loads(out)
    assert [r["run_id"] for r in rows] == [ids["heur_unfinished"], ids["dqn"]]
    assert rows[0]["mean"] == 999


def test_report_formats_parse(db, capsys, tmp_path):
    path, ids = db
    code, out, _ = run_cli(capsys, "report", "--db", path, "--format", "csv")
    assert code == 0
    frame = pd.read_csv(io.StringIO(out))
    assert list(frame.columns) == list(TB.ROW_KEYS)
    assert frame.loc[frame.run_id == ids["heur"], "mean"].item() == pytest.approx(3.0)

    code, out, _ = run_cli(capsys, "report", "--db", path, "--format", "markdown")
    lines = out.splitlines()
    assert lines[0] == "| " + " | ".join(FM.TABLE_HEADERS) + " |"
    assert lines[0].startswith("| Configuration | Constraint | Rerank | H | K | Mean | Med. | "
                               "Steps | %>0 | ms/dec | Mask% | Regret (mean / p90) |")
    assert len(lines) == 2 + 4
    assert lines[2].startswith("| No Mask + Heur | none | heuristic | 8 | 3 | 5.00 |")

    code, out, _ = run_cli(capsys, "report", "--db", path, "--format", "latex")
    spec = re.search(r"\\begin\{tabular\}\{([lc]+)\}", out).group(1)
    assert len(spec) == len(FM.TABLE_HEADERS) == 20
    body = out.split("\\toprule")[1].split("\\bottomrule")[0]
    table_lines = [ln for ln in body.splitlines() if ln.endswith("\\\\")]
    assert len(table_lines) == 1 + 4
    for ln in table_lines:
        assert len(re.findall(r"(?<!\\)&", ln)) == len(spec) - 1
    assert "\\end{tabular}" in out and "Mask\\%" in out and "Mask + DQN ($H$=8)" in out

    target = tmp_path / "table.md"
    code, out, err = run_cli(capsys, "report", "--db", path, "--out", str(target))
    assert code == 0 and out == "" and target.read_text().startswith("| Configuration")


def test_compare_paper(db, capsys):
    path, ids = db
    code, out, _ = run_cli(capsys, "report", "--db", path, "--format", "json", "--compare-paper")
    assert code == 0
    rows = json.loads(out)
    assert [r["label"] for r in rows][:8] == list(TB.PAPER_LABELS)
    heur = next(r for r in rows if r["label"] == "Mask + Heur")
    assert heur["run_id"] == ids["heur"]
    assert (heur["paper_mean"], heur["paper_ms_per_decision"], heur["paper_mask_pct"]) == \
        (0.89, 2761.0, 46.3)
    dqn = next(r for r in rows if r["label"] == "Mask + DQN (H=8)")
    assert (dqn["paper_regret_mean"], dqn["paper_regret_p90"]) == (17.59, 36.6)
    missing = next(r for r in rows if r["label"] == "Mask + Hybrid")
    assert missing["run_id"] is None and missing["mean"] is None and missing["paper_mean"] == 0.89
    assert rows[-1]["label"] is None and rows[-1]["paper_mean"] is None

    code, out, _ = run_cli(capsys, "report", "--db", path, "--compare-paper")
    lines = out.splitlines()
    assert any(ln.startswith("| Mask + Heur (K=16) (paper) | mask | heuristic | 8 | 16 | 0.31 |")
               for ln in lines)
    assert len(lines) == 2 + 8 + 8 + 1  # 8 of ours (3 placeholders) + 8 paper + unlabelled
    code, out, _ = run_cli(capsys, "report", "--db", path, "--compare-paper", "--format", "csv")
    assert "paper_mean" in pd.read_csv(io.StringIO(out)).columns


# ---------------------------------------------------------------------------- regret
def test_regret_matches_hand(db, capsys):
    path, ids = db
    code, out, err = run_cli(capsys, "regret", "--db", path, "--label", "Mask + DQN (H=8)",
                             "--run", ids["heur"], "--format", "json")
    assert code == 0, err
    rows = json.loads(out)
    assert [r["run_id"] for r in rows] == [ids["heur"], ids["dqn"]]
    assert tuple(rows[0]) == TB.REGRET_KEYS
    assert_close(rows[0], hand_regret_row("heur"))
    want = hand_regret_row("dqn")
    # 11 decisions with critic values: 1 has < 3 usable pairs, 1 a constant critic, 2 a
    # constant rollout ranking; the other 7 count
    assert want["spearman_decisions"] == 7
    assert_close(rows[1], want)
    code, out, _ = run_cli(capsys, "regret", "--db", path, "--format", "csv")
    frame = pd.read_csv(io.StringIO(out))
    assert list(frame.columns) == list(TB.REGRET_KEYS) and len(frame) == 4
    code, out, _ = run_cli(capsys, "regret", "--db", path)
    assert out.startswith("| Configuration | Run | Decisions |")
    code, out, _ = run_cli(capsys, "regret", "--db", path, "--format", "latex")
    assert "\\begin{tabular}" in out


def test_quartiles_and_spearman_units():
    dec = pd.DataFrame({"episode": [0] * 5 + [1] * 2 + [2], "step": [0, 1, 2, 3, 4, 0, 1, 0]})
    # L=5: t=0..4 -> floor(4t/5) = 0,0,1,2,3 ; L=2: 0,2 ; L=1: 0
    assert ST.progress_quartiles(dec).tolist() == [0, 0, 1, 2, 3, 0, 2, 0]
    a = np.array([[1.0, 2.0, 2.0, NINF, 5.0], [1.0, 1.0, 1.0, 2.0, 3.0]])
    b = np.array([[3.0, 1.0, 2.0, 0.0, NINF], [1.0, 2.0, 3.0, 4.0, 5.0]])
    got = ST.spearman_rows(a, b)
    assert got[0] == pytest.approx(h_spearman(a[0].tolist(), b[0].tolist()))
    assert got[1] == pytest.approx(h_spearman(a[1].tolist(), b[1].tolist()))
    assert ST.iqm([1, 2, 3, 4, 100, 0, 7, 9]) == pytest.approx(h_iqm([1, 2, 3, 4, 100, 0, 7, 9]))


# ---------------------------------------------------------------------------- show
def test_show_renders(db, capsys):
    path, ids = db
    code, out, err = run_cli(capsys, "show", ids["dqn"], "--episode", "2", "--step", "0",
                             "--db", path)
    assert code == 0, err
    assert "▓▓" in out and "regret" in out and "15" in out
    first = RUNS["dqn"]["episodes"][2][3][0]
    assert "9.000" in out and "critic" in out  # candidate 0's critic value
    game = T.TetrisGame(0, 2, 2000)
    assert f"{T.PIECE_NAMES[game.piece]}    next {T.PIECE_NAMES[game.next_piece]}" in out
    assert f"{hand_regret(first[0], first[1]):.4g}" in out
    code, out, _ = run_cli(capsys, "show", ids["expert"], "--episode", "0", "--db", path)
    assert code == 0 and "r=0 x=5" in out  # expert candidates are actions


def test_show_gif(db, capsys, tmp_path):
    from PIL import Image

    path, ids = db
    gif = tmp_path / "ep.gif"
    code, _, err = run_cli(capsys, "show", ids["heur"], "--episode", "1", "--gif", str(gif),
                           "--db", path)
    assert code == 0, err
    with Image.open(gif) as im:
        assert im.format == "GIF" and im.n_frames == 5


def test_figures(db, capsys, tmp_path):
    path, _ = db
    out_dir = tmp_path / "figs"
    code, out, err = run_cli(capsys, "report", "--db", path, "--figures", str(out_dir))
    assert code == 0, err
    pngs = sorted(p.name for p in out_dir.iterdir())
    assert pngs == sorted(["masking_effect.png", "compute_frontier.png", "k_scaling.png"])
    for p in out_dir.iterdir():
        assert p.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_pareto_front():
    from difftetris_cli.analysis.figures import pareto_front

    # (ms, score): b is slower and worse than a; c is slower and better; d ties a
    assert pareto_front([10, 20, 30, 10], [1.0, 0.5, 2.0, 1.0]) == [0, 3, 2]


# ---------------------------------------------------------------------------- errors
def one_line_error(code, out, err) -> str:
    assert code == 2 and out == ""
    lines = err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("Error: ")
    return lines[0]


def test_errors(db, capsys, tmp_path):
    path, ids = db
    empty = tmp_path / "empty.db"
    Registry(empty).close()
    msg = one_line_error(*run_cli(capsys, "report", "--db", str(empty)))
    assert "no eval runs" in msg
    one_line_error(*run_cli(capsys, "regret", "--db", str(empty)))
    one_line_error(*run_cli(capsys, "report", "--db", str(tmp_path / "missing.db")))
    msg = one_line_error(*run_cli(capsys, "report", "--db", path, "--run", "eval-nope"))
    assert "eval-nope" in msg
    msg = one_line_error(*run_cli(capsys, "report", "--db", path, "--run", ids["train"]))
    assert "train-dqn" in msg
    msg = one_line_error(*run_cli(capsys, "regret", "--db", path, "--label", "No Such"))
    assert "No Such" in msg
    one_line_error(*run_cli(capsys, "show", "eval-nope", "--episode", "0", "--db", path))
    msg = one_line_error(*run_cli(capsys, "show", ids["heur"], "--episode", "7", "--db", path))
    assert "episode 7" in msg
    msg = one_line_error(*run_cli(capsys, "show", ids["heur"], "--episode", "0", "--step", "9",
                                  "--db", path))
    assert "step 9" in msg and "0..2" in msg
    one_line_error(*run_cli(capsys, "report", "--db", path, "--format", "xml"))


def test_docs_table(db, tmp_path):
    import importlib.util

    path, ids = db
    script = ROOT / "benchmarks" / "docs_table.py"
    spec = importlib.util.spec_from_file_location("docs_table", script)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    out = tmp_path / "table.md"
    assert module.main(["--db", path, "--out", str(out)]) == 0
    text = out.read_text()
    assert "Mask + Heur (paper)" in text and ids["heur"] in text and "Machine" in text
    assert "--label 'Mask + DQN (H=8)'" in text
    assert module.main(["--db", str(tmp_path / "none.db"), "--out", str(out)]) == 2
