"""A cost model of a causal decision: ms as a function of K, H and M, fitted to a grid.

    .venv/bin/python benchmarks/cost_model.py [--denoiser v2] [--rerank heuristic]
        [--tail survival] [--decisions 15] [--json F]
    .venv/bin/python benchmarks/cost_model.py --predict-makefile Makefile [--set WORKERS=2]
        [--fit docs/bench/cost_model_v2.json ...] [--registry DB ...] [--check DB] [--json F]

Times ``bench`` (1 thread, fp32, the bench's fixed states) on K in (16, 64, 256), H in
(2, 4, 8), M in (1, 4) with the heuristic rerank and the survival tail (or ``--rerank``,
``--tail``: docs/bench/cost_model_score.json is the score planner's), then fits by least
squares

    ms = a + b * H + c * (K * M * (H - 2)) + d * K

(a fixed cost per decision, a per-position cost, the tail's per candidate-step cost, the
beam's per-candidate cost) and prints the coefficients, each point's measured and fitted
ms, and the fit's worst relative error. Say whether the machine was idle when you quote it.

``--predict-makefile`` times nothing. It reads the fit (``--fit``) and the rows of a
Makefile target (``--target``, default ``table-score``: its prerequisites, each a rule whose
recipe is a ``difftetris eval``; make's variables expanded, ``--set VAR=VALUE`` as on make's
command line) and predicts each row's ms per decision and hours, from the fit of the row's
rerank and tail where one of the ``--fit`` files is (repeat ``--fit``), else the first:

    hours = episodes x decisions per episode x ms / min(workers, episodes) / 3.6e6

where decisions per episode is the mean of a registry run of the same configuration at the
same cap (``--registry``, first the row's seed, then the most episodes) and the cap where
there is none (an upper bound). Workers are assumed to run in parallel at one process's
speed. A row the fit does not cover is marked: ``fit`` (v2's network, heuristic rerank,
survival tail, K and H inside the grid), ``sampler only`` (v2's network but a rerank or a
tail the grid did not time: the number is the sampler's cost alone) or ``not covered`` (the
expert and the critic planners, another network: no number). Every eval run of the
registries that matches a row, and every eval run of ``--check``, is set beside the
prediction: measured mean latency_ms, the sum of latency_ms, the wall time (the run's start
to its finish) and the workers it ran with, against the prediction for its own decisions.
"""

from __future__ import annotations

import argparse
import itertools
import json
import re
import shlex
import sqlite3
from datetime import datetime
from pathlib import Path

COEF_NAMES = ("fixed ms", "ms per position", "ms per tail candidate-step", "ms per candidate")

# --predict-makefile's domain: what the grid above timed.
FIT_DENOISERS = ("v2", "tetris")
"""The networks the fit stands for: v2, and ``tetris`` (fine-tuned from v2: the same
architecture and 496,376 parameters, weights/denoiser_tetris.json)."""
FIT_RERANK, FIT_TAIL = "heuristic", "survival"
FIT_K, FIT_H = (16, 256), (2, 8)

EVAL_DEFAULTS = {
    "planner": "diffusion", "episodes": 5, "seed": 0, "max_steps": 2000, "K": 64, "H": 4,
    "futures": 1, "tail": "survival", "rerank": "heuristic", "denoiser": None, "dqn": None,
    "value": None, "expert_eval": "eltetris", "gamma": 0.9, "tau": 1.0, "constraint": "mask",
    "precision": "fp32", "death_penalty": 100.0, "oracle_pieces": False, "workers": 1,
}
"""``EvalConfig``'s defaults of the options that matter here (checked against it by the CLI,
kept here so that the arithmetic imports no torch)."""
INT_OPTIONS = ("episodes", "seed", "max_steps", "K", "H", "futures", "workers", "threads")
FLOAT_OPTIONS = ("gamma", "tau", "death_penalty", "alpha")
CRITIC_RERANKS = ("dqn", "hybrid", "mpc")
LOAD_NOTE = ("registry runs were measured under unknown load: a 2-core machine shared with "
             "other jobs; the fit was timed idle, 1 process")


def features(K: int, H: int, M: int) -> list[float]:
    return [1.0, float(H), float(K * M * max(H - 2, 0)), float(K)]


# ------------------------------------------------------------------------- the grid


def run_grid(args: argparse.Namespace) -> None:
    import numpy as np

    from difftetris_cli.benchmarking.bench import (
        BenchConfig,
        load_bench_denoiser,
        realistic_states,
        run_bench,
    )

    model, source, arch = load_bench_denoiser(args.denoiser)
    states = realistic_states(args.decisions, 0)
    grid = []
    for K, H, M in itertools.product((16, 64, 256), (2, 4, 8), (1, 4)):
        if H <= 2 and M > 1:  # no tail: the futures play no part
            continue
        cfg = BenchConfig(denoiser=args.denoiser, K=K, H=H, futures=M, rerank=args.rerank,
                          tail=args.tail, decisions=args.decisions, sequential=False)
        r = run_bench(cfg, model=model, source=source, arch=arch, states=states,
                      progress=None)
        grid.append({"K": K, "H": H, "M": M, "ms": r["batched_ms"],
                     "cpu_ms": r.get("batched_cpu_ms")})
        print(f"K={K:4d} H={H} M={M}: {r['batched_ms']:7.2f} ms", flush=True)
    X = np.array([features(g["K"], g["H"], g["M"]) for g in grid])
    y = np.array([g["ms"] for g in grid])
    coef, *_ = np.linalg.lstsq(X, y, rcond=None)
    fit = X @ coef
    worst = float(np.max(np.abs(fit - y) / y))
    print("fit: " + ", ".join(f"{n} {c:.4f}" for n, c in zip(COEF_NAMES, coef, strict=True)))
    print(f"worst relative error {worst:.1%}")
    for g, f in zip(grid, fit, strict=True):
        g["fit_ms"] = float(f)
    if args.json:
        with open(args.json, "w") as fh:
            json.dump({"denoiser": args.denoiser, "rerank": args.rerank, "tail": args.tail,
                       "grid": grid,
                       "coef": dict(zip(COEF_NAMES, map(float, coef), strict=True)),
                       "worst_rel_error": worst}, fh, indent=2)


# ------------------------------------------------------------------ the prediction


def predict_ms(coef: dict[str, float], K: int, H: int, M: int) -> float:
    """The fit's ms per decision at (K, H, M)."""
    return sum(coef[n] * x for n, x in zip(COEF_NAMES, features(K, H, M), strict=True))


def row_hours(ms: float, episodes: int, steps: float, workers: int) -> float:
    """Hours of ``episodes`` episodes of ``steps`` decisions at ``ms`` each on ``workers``
    parallel processes (no more of them busy than there are episodes)."""
    if workers < 1:
        raise ValueError(f"workers must be >= 1 here (got {workers}; 0 means all cores)")
    return episodes * steps * ms / min(workers, episodes) / 3.6e6


def coverage(cfg: dict, fit_rerank: str = FIT_RERANK, fit_tail: str = FIT_TAIL
             ) -> tuple[str, list[str]]:
    """``fit``, ``sampler only`` or ``not covered``, and why, for a fit timed with
    ``fit_rerank`` and ``fit_tail``."""
    if cfg["planner"] != "diffusion":
        return "not covered", [f"planner {cfg['planner']}: no sampler"]
    if cfg["denoiser"] not in FIT_DENOISERS:
        return "not covered", [f"denoiser {cfg['denoiser'] or '(default)'} is not v2's network"]
    notes = []
    if cfg["rerank"] != fit_rerank:
        notes.append(f"rerank {cfg['rerank']} not timed (the fit: {fit_rerank})")
    if cfg["tail"] != fit_tail:
        notes.append(f"tail {cfg['tail']} not timed (the fit: {fit_tail})")
    for name, v, (lo, hi) in (("K", cfg["K"], FIT_K), ("H", cfg["H"], FIT_H)):
        if not lo <= v <= hi:
            notes.append(f"{name}={v} outside the grid ({lo}-{hi})")
    if cfg["constraint"] != "mask" or cfg["precision"] != "fp32":
        notes.append("not masked fp32")
    return ("fit" if not notes else "sampler only"), notes


def as_fits(coef) -> list[dict]:
    """Fits as ``{"coef", "rerank", "tail", "name"}``: a list of fit files' contents, or one
    bare coefficient dict (a fit of the heuristic rerank and the survival tail)."""
    if isinstance(coef, dict) and "fixed ms" in coef:
        coef = [{"coef": coef}]
    return [{"coef": f["coef"], "rerank": f.get("rerank", FIT_RERANK),
             "tail": f.get("tail", FIT_TAIL), "name": f.get("name", "fit")} for f in coef]


def choose_fit(cfg: dict, fits: list[dict]) -> tuple[dict, str, list[str]]:
    """The first fit whose rerank and tail are the row's (``fit``), else the first fit with
    the row's ``sampler only`` or ``not covered`` status and notes."""
    first = None
    for f in fits:
        status, notes = coverage(cfg, f["rerank"], f["tail"])
        if status == "fit":
            return f, status, notes
        first = first or (f, status, notes)
    return first


def match_key(cfg: dict) -> tuple:
    """What decides a run's decisions and their cost (not seed, episodes, workers)."""
    if cfg["planner"] == "expert":
        return ("expert", cfg["expert_eval"])
    if cfg["planner"] == "dqn":
        return ("dqn", cfg["dqn"])
    key = [cfg["planner"], cfg["denoiser"], cfg["K"], cfg["H"], cfg["futures"], cfg["tail"],
           cfg["rerank"], cfg["constraint"], cfg["precision"], cfg["tau"],
           cfg["death_penalty"], cfg["oracle_pieces"]]
    if cfg["rerank"] in CRITIC_RERANKS:
        key += [cfg["dqn"], cfg["gamma"]]
    if cfg["rerank"] == "value":
        key.append(cfg["value"])
    return tuple(key)


# make: variables, $(...) expansion, rules


def _logical_lines(text: str) -> list[str]:
    return re.sub(r"\\\n[ \t]*", " ", text).split("\n")


def make_variables(text: str, overrides: dict[str, str] | None = None) -> dict[str, str]:
    """The Makefile's variables as written (``?=`` sets only an unset one; command-line
    ``overrides`` win), unexpanded."""
    out: dict[str, str] = {}
    for line in _logical_lines(text):
        m = re.match(r"^([A-Za-z_][A-Za-z0-9_]*)\s*(\?=|:=|=)\s*(.*?)\s*$", line)
        if m and not (m.group(2) == "?=" and m.group(1) in out):
            out[m.group(1)] = m.group(3)
    out.update(overrides or {})
    return out


def _split_top(s: str, sep: str = ",") -> list[str]:
    parts, depth, cur = [], 0, ""
    for ch in s:
        depth += ch == "("
        depth -= ch == ")"
        if ch == sep and depth == 0:
            parts.append(cur)
            cur = ""
        else:
            cur += ch
    return parts + [cur]


def expand(s: str, variables: dict[str, str], depth: int = 0) -> str:
    """make's ``$(VAR)`` and ``$(if COND,THEN[,ELSE])``; an unknown variable is empty."""
    if depth > 20:
        raise ValueError("recursive make variable")
    out, i = "", 0
    while i < len(s):
        if s.startswith("$(", i):
            j, level = i + 2, 1
            while j < len(s) and level:
                level += {"(": 1, ")": -1}.get(s[j], 0)
                j += 1
            inner = s[i + 2:j - 1]
            if inner.startswith("if "):
                cond, then, *rest = _split_top(inner[3:]) + [""]
                pick = then if expand(cond, variables, depth + 1).strip() else rest[0]
                out += expand(pick, variables, depth + 1)
            else:
                out += expand(variables.get(inner.strip(), ""), variables, depth + 1)
            i = j
        else:
            out += s[i]
            i += 1
    return out


def _rule(lines: list[str], target: str) -> tuple[str, list[str]]:
    """A rule's prerequisites and recipe lines (unexpanded)."""
    head = re.compile(rf"^{re.escape(target)}\s*:(?!=)(.*)$")
    for n, line in enumerate(lines):
        m = head.match(line)
        if m:
            recipe = []
            for nxt in lines[n + 1:]:
                if not nxt.startswith("\t"):
                    break
                recipe.append(nxt.strip())
            return m.group(1), recipe
    raise ValueError(f"no rule for {target}")


def parse_eval(command: str) -> dict:
    """The ``difftetris eval`` options of one shell command, over ``EVAL_DEFAULTS``."""
    tokens = shlex.split(command)
    at = next(i for i, t in enumerate(tokens) if t == "eval")
    cfg = dict(EVAL_DEFAULTS)
    rest = tokens[at + 1:]
    i = 0
    while i < len(rest):
        tok = rest[i]
        if not tok.startswith("--"):
            raise ValueError(f"unexpected argument {tok!r} in {command!r}")
        name, value = tok[2:], None
        if "=" in name:
            name, value = name.split("=", 1)
        elif i + 1 < len(rest) and not rest[i + 1].startswith("--"):
            value, i = rest[i + 1], i + 1
        name = name.replace("-", "_")
        value = True if value is None else value
        if name in INT_OPTIONS:
            value = int(value)
        elif name in FLOAT_OPTIONS:
            value = float(value)
        cfg[name] = value
        i += 1
    return cfg


def makefile_rows(text: str, target: str = "table-score",
                  overrides: dict[str, str] | None = None) -> list[dict]:
    """Each prerequisite of ``target`` whose recipe runs ``difftetris eval``: its name and
    the eval's options."""
    variables = make_variables(text, overrides)
    lines = _logical_lines(text)
    prereqs, _ = _rule(lines, target)
    rows = []
    for name in expand(prereqs, variables).split():
        _, recipe = _rule(lines, name)
        for line in recipe:
            command = expand(line, variables)
            if re.search(r"(^|\s)\S*difftetris\s+eval(\s|$)", command):
                rows.append({"row": name, "config": parse_eval(command)})
    return rows


# registries


def _when(s: str | None) -> datetime | None:
    return datetime.fromisoformat(s.replace("Z", "+00:00")) if s else None


def registry_runs(db: str) -> list[dict]:
    """Every eval run of a registry with its decisions, latency and wall time."""
    con = sqlite3.connect(f"file:{db}?mode=ro", uri=True)
    try:
        eps = {r: (n, s) for r, n, s in con.execute(
            "SELECT run_id, COUNT(*), SUM(steps) FROM episodes GROUP BY run_id")}
        dec = {r: (n, s) for r, n, s in con.execute(
            "SELECT run_id, COUNT(*), SUM(latency_ms) FROM decisions GROUP BY run_id")}
        runs = []
        for run_id, label, config, status, started, finished in con.execute(
                "SELECT run_id, label, config, status, started_at, finished_at FROM runs "
                "WHERE command = 'eval' ORDER BY started_at"):
            cfg = dict(EVAL_DEFAULTS) | json.loads(config)
            n_ep, steps = eps.get(run_id, (0, 0))
            n_dec, lat = dec.get(run_id, (0, 0.0))
            t0, t1 = _when(started), _when(finished)
            wall = (t1 - t0).total_seconds() if status == "complete" and t0 and t1 else None
            runs.append({"db": db, "run_id": run_id, "label": label, "status": status,
                         "config": cfg, "seed": cfg["seed"], "max_steps": cfg["max_steps"],
                         "workers": cfg["workers"], "episodes": n_ep, "decisions": n_dec,
                         "mean_steps": steps / n_ep if n_ep else None,
                         "latency_sum_h": (lat or 0.0) / 3.6e6,
                         "mean_ms": lat / n_dec if n_dec else None, "wall_s": wall})
        return runs
    finally:
        con.close()


def _ratio(a: float | None, b: float | None) -> float | None:
    return a / b if a is not None and b else None


def compare_run(run: dict, ms: float | None) -> dict:
    """A registry run beside the prediction for its own decisions."""
    out = {k: run[k] for k in ("db", "run_id", "label", "seed", "workers", "episodes",
                               "decisions", "mean_steps", "mean_ms", "latency_sum_h")}
    out["wall_h"] = run["wall_s"] / 3600 if run["wall_s"] is not None else None
    out["predicted_ms"] = ms
    if ms is not None and run["decisions"]:
        out["predicted_latency_sum_h"] = run["decisions"] * ms / 3.6e6
        out["predicted_wall_h"] = out["predicted_latency_sum_h"] / min(
            max(run["workers"], 1), max(run["episodes"], 1))
    else:
        out["predicted_latency_sum_h"] = out["predicted_wall_h"] = None
    out["ms_ratio"] = _ratio(run["mean_ms"], ms)
    out["wall_ratio"] = _ratio(out["wall_h"], out["predicted_wall_h"])
    return out


def predict_rows(rows: list[dict], coef, runs: list[dict]) -> list[dict]:
    """Each Makefile row's predicted ms and hours, and the registry runs that match it.
    ``coef``: one coefficient dict, or fits (``as_fits``); each row takes the fit of its
    rerank and tail where there is one."""
    out = []
    fits = as_fits(coef)
    for row in rows:
        cfg = row["config"]
        fit, status, notes = choose_fit(cfg, fits)
        ms = predict_ms(fit["coef"], cfg["K"], cfg["H"], cfg["futures"]) \
            if status != "not covered" else None
        matched = [r for r in runs if match_key(r["config"]) == match_key(cfg)]
        same_cap = [r for r in matched if r["max_steps"] == cfg["max_steps"] and r["episodes"]]
        same_cap.sort(key=lambda r: (r["seed"] != cfg["seed"], -r["episodes"]))
        if same_cap:
            src = same_cap[0]
            steps = src["mean_steps"]
            steps_from = f"mean of {src['db']} {src['run_id']} (seed {src['seed']}, " \
                         f"{src['episodes']} episodes)"
        else:
            steps, steps_from = float(cfg["max_steps"]), "the cap (no matching run)"
        episodes, workers = cfg["episodes"], cfg["workers"]
        out.append({
            "row": row["row"], "label": cfg.get("label"), "coverage": status, "notes": notes,
            "fit": fit["name"],
            "K": cfg["K"], "H": cfg["H"], "M": cfg["futures"], "tail": cfg["tail"],
            "rerank": cfg["rerank"], "denoiser": cfg["denoiser"], "planner": cfg["planner"],
            "episodes": episodes, "workers": workers, "max_steps": cfg["max_steps"],
            "predicted_ms": ms, "steps_per_episode": steps, "steps_from": steps_from,
            "predicted_h": row_hours(ms, episodes, steps, workers) if ms is not None else None,
            "predicted_h_at_cap": (row_hours(ms, episodes, cfg["max_steps"], workers)
                                   if ms is not None else None),
            "measured": [compare_run(r, ms) for r in matched]})
    return out


def _total(rows: list[dict], key: str) -> float:
    return sum(r[key] for r in rows if r[key] is not None)


def predict(makefile_text: str, coef, runs: list[dict],
            target: str = "table-score", overrides: dict[str, str] | None = None,
            check_runs: list[dict] | None = None) -> dict:
    rows = predict_rows(makefile_rows(makefile_text, target, overrides), coef, runs)
    covered = [r for r in rows if r["predicted_h"] is not None]
    check = []
    fits = as_fits(coef)
    for run in check_runs or []:
        c = run["config"]
        fit, status, notes = choose_fit(c, fits)
        ms = predict_ms(fit["coef"], c["K"], c["H"], c["futures"]) \
            if status != "not covered" else None
        check.append(compare_run(run, ms) | {"coverage": status, "notes": notes,
                                             "fit": fit["name"]})
    return {
        "target": target, "overrides": overrides or {},
        "fits": [{"name": f["name"], "rerank": f["rerank"], "tail": f["tail"],
                  "coef": f["coef"]} for f in fits],
        "assumptions": [
            "hours = episodes x decisions per episode x predicted ms / min(workers, episodes)",
            "decisions per episode: the mean of a registry run of the same configuration and "
            "cap (the row's seed first), else the cap (an upper bound)",
            "workers run in parallel at the speed of one idle process (the fit's condition)",
            "'sampler only': the fit's ms for the row's K, H and M; the rerank's or tail's own "
            "cost, which the grid did not time, is not in it",
            LOAD_NOTE],
        "rows": rows,
        "totals": {"rows": len(rows), "predicted_rows": len(covered),
                   "not_covered": [r["row"] for r in rows if r["predicted_h"] is None],
                   "predicted_h": _total(covered, "predicted_h"),
                   "predicted_h_at_cap": _total(covered, "predicted_h_at_cap")},
        "check": check}


def _f(x: float | None, fmt: str) -> str:
    return "—" if x is None else format(x, fmt)


def markdown(result: dict) -> str:
    lines = ["| row | coverage | K, H, M | predicted ms | decisions / episode | predicted h "
             "| measured (registry run): ms, wall h, workers | ratio ms, wall |",
             "|---|---|---|---|---|---|---|---|"]
    for r in result["rows"]:
        steps = "cap" if r["steps_from"].startswith("the cap") else f"{r['steps_per_episode']:.0f}"
        meas = "; ".join(f"{m['run_id'][-6:]} ({Path(m['db']).name}): {_f(m['mean_ms'], '.1f')}, "
                         f"{_f(m['wall_h'], '.3f')}, {m['workers']}" for m in r["measured"]) or "—"
        ratio = "; ".join(f"{_f(m['ms_ratio'], '.2f')}, {_f(m['wall_ratio'], '.2f')}"
                          for m in r["measured"]) or "—"
        khm = "—" if r["predicted_ms"] is None else f"{r['K']}, {r['H']}, {r['M']}"
        lines.append(f"| {r['row']} | {r['coverage']} | {khm} | "
                     f"{_f(r['predicted_ms'], '.1f')} | {steps} | {_f(r['predicted_h'], '.2f')} "
                     f"| {meas} | {ratio} |")
    t = result["totals"]
    lines.append(f"\n{t['predicted_rows']} of {t['rows']} rows predicted: "
                 f"{t['predicted_h']:.2f} h ({t['predicted_h_at_cap']:.2f} h if all reach the "
                 f"cap); not covered: {', '.join(t['not_covered']) or 'none'}")
    if result["check"]:
        lines += ["", "| run | coverage | predicted ms | measured ms | ratio | decisions | "
                  "workers | predicted wall h | measured wall h | ratio | latency sum h |",
                  "|---|---|---|---|---|---|---|---|---|---|---|"]
        for c in result["check"]:
            lines.append(
                f"| {c['label']} | {c['coverage']} | {_f(c['predicted_ms'], '.1f')} | "
                f"{_f(c['mean_ms'], '.1f')} | {_f(c['ms_ratio'], '.2f')} | {c['decisions']} | "
                f"{c['workers']} | {_f(c['predicted_wall_h'], '.3f')} | "
                f"{_f(c['wall_h'], '.3f')} | {_f(c['wall_ratio'], '.2f')} | "
                f"{c['latency_sum_h']:.3f} |")
    return "\n".join(lines)


def _check_defaults() -> None:
    from difftetris_cli.evaluation.config import EvalConfig

    real = EvalConfig().to_dict()
    stale = {k: (v, real[k]) for k, v in EVAL_DEFAULTS.items() if real.get(k) != v}
    if stale:
        raise SystemExit(f"EVAL_DEFAULTS is stale (here, EvalConfig): {stale}")


def run_predict(args: argparse.Namespace) -> None:
    _check_defaults()
    fits = []
    for path in args.fit or ["docs/bench/cost_model_v2.json"]:
        with open(path) as fh:
            fits.append(json.load(fh) | {"name": Path(path).name})
    overrides = dict(s.split("=", 1) for s in args.set)
    runs = [r for db in args.registry if Path(db).exists() for r in registry_runs(db)]
    check = registry_runs(args.check) if args.check and Path(args.check).exists() else []
    result = predict(Path(args.predict_makefile).read_text(), fits, runs,
                     target=args.target, overrides=overrides, check_runs=check)
    result |= {"fit_files": args.fit, "fit_denoisers": [f.get("denoiser") for f in fits],
               "fit_worst_rel_errors": [f.get("worst_rel_error") for f in fits],
               "makefile": args.predict_makefile, "registries": list(args.registry),
               "check_db": args.check}
    print(markdown(result))
    if args.json:
        with open(args.json, "w") as fh:
            json.dump(result, fh, indent=2)
            fh.write("\n")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--denoiser", default="v2")
    ap.add_argument("--decisions", type=int, default=15)
    ap.add_argument("--json", default=None, help="write the grid and the fit (or the "
                    "prediction) here")
    ap.add_argument("--predict-makefile", metavar="MAKEFILE", default=None,
                    help="time nothing: predict the hours of a Makefile target's eval rows")
    ap.add_argument("--target", default="table-score")
    ap.add_argument("--set", action="append", default=[], metavar="VAR=VALUE",
                    help="a make variable, as on make's command line (WORKERS=2)")
    ap.add_argument("--fit", action="append", default=None,
                    help="a grid's fit (repeat: each row takes the fit of its rerank and "
                    "tail; default docs/bench/cost_model_v2.json)")
    ap.add_argument("--rerank", default="heuristic", help="the grid's rerank")
    ap.add_argument("--tail", default="survival", help="the grid's tail")
    ap.add_argument("--registry", action="append", default=None,
                    help="registries whose eval runs are matched to the rows (default: "
                    "data/horizon.db, data/value.db, runs.db, data/pipeline.db)")
    ap.add_argument("--check", default="data/horizon.db",
                    help="a registry whose every eval run is set beside the prediction")
    args = ap.parse_args()
    if args.predict_makefile:
        if args.registry is None:
            args.registry = ["data/horizon.db", "data/value.db", "runs.db", "data/pipeline.db"]
        run_predict(args)
    else:
        run_grid(args)


if __name__ == "__main__":
    main()
