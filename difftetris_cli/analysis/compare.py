"""Paired comparison of two evaluation runs (``difftetris compare``).

Two eval runs with the same seed play the same piece sequences: episode i of each run
sees the pieces of ``(seed, i)`` (DESIGN.md §1, common random numbers). So their
episodes pair up by episode index, and the comparison is made on the per-pair
differences ``d_i = metric_A(i) - metric_B(i)``, which removes the variance the piece
sequences share. The functions here are pure reads of a
:class:`~difftetris_cli.runs.registry.Registry`; they raise ``UserError`` and
never print (the CLI in ``cli/compare.py`` only parses options and prints).

Definitions (the project's choices):

* Runs. ``--label L`` picks, among the eval runs labelled L (whatever their status:
  an interrupted run's finished episodes are as valid as a complete run's), the one
  with the most finished episodes (``episodes`` rows); ties go to the latest started
  (``started_at``, then insertion order). ``--run RUN_ID`` names an eval run exactly.
  Only runs of command ``eval`` count. The two runs must differ.
* Seeds. A run's seed is its config's ``"seed"`` (or, for a config without one, the
  single ``episodes.seed`` its rows record). Runs with different seeds (or an
  unknown seed) are refused: their episodes saw different pieces and do not pair.
* Pairs. The episode indices both runs have finished (intersection of their
  ``episodes`` rows); episodes only one run has are left out (counted in
  ``episodes_a`` / ``episodes_b``). No common episode is an error.
* ``mean_a``, ``mean_b``: means of the metric over the paired episodes only;
  ``mean_diff = mean_a - mean_b`` (= mean of the differences).
* CI: 95% **percentile** bootstrap of the mean difference,
  ``scipy.stats.bootstrap((d,), np.mean, method="percentile")`` with
  ``n_resamples=10_000`` and the generator ``numpy.random.default_rng(0)``, so the output
  is reproducible. Resampling the differences is resampling the pairs: it is the paired
  bootstrap. Percentile, not BCa, because it is the report's CI method too
  (``statistics.bootstrap_ci``) and it stays defined for degenerate samples (all
  differences equal gives ``[d, d]``, where BCa gives NaN).
* p-value: two-sided Wilcoxon signed-rank test on the differences,
  ``scipy.stats.wilcoxon(d)`` with scipy's defaults (``zero_method="wilcox"``: zero
  differences are dropped; ``method="auto"``: exact for small samples without ties or
  zeros, the normal approximation otherwise). When every difference is 0 the p-value
  is 1.0 (no evidence of any difference; scipy itself raises or warns there).
* ``a_wins``, ``ties``, ``b_wins``: the shares of pairs with ``A > B`` strictly,
  ``A == B`` and ``A < B`` (they sum to 1).
* Small samples: with fewer than 2 pairs no bootstrap CI or test exists:
  ``ci_low``, ``ci_high`` and ``p_value`` are ``None`` (``null`` in json, and the
  markdown says why). A p-value scipy cannot compute (NaN) is also ``None``.
"""

from __future__ import annotations

import json
import math
import warnings
from collections.abc import Sequence
from typing import Any

import numpy as np

from ..errors import UserError
from ..runs.registry import Registry
from .statistics import BOOTSTRAP_RESAMPLES, BOOTSTRAP_SEED, CI_LEVEL, bootstrap_ci
from .table import episode_metrics_frame, eval_runs, get_eval_run

METRICS = ("score", "steps", "points_per_line", "tetris_share")
"""Per-episode figures that can be compared (``--metric``): the episode's columns and
DESIGN §11's per-episode score metrics (0 where an episode cleared no line)."""
FORMATS = ("markdown", "json")
CI_METHOD = "percentile"
"""The bootstrap method of :func:`~.statistics.bootstrap_ci` (reported as ``ci_method``)."""
KNOWN_LABELS_SHOWN = 8
"""At most this many known labels are listed in an unknown-label error."""

RESULT_KEYS = (
    "label_a", "label_b", "run_a", "run_b", "metric", "seed", "episodes_a", "episodes_b",
    "n_pairs", "mean_a", "mean_b", "mean_diff", "ci_low", "ci_high", "ci_level",
    "ci_method", "p_value", "a_wins", "ties", "b_wins",
)
"""Keys of a comparison (``--format json``), in this order."""

STAT_KEYS = ("n_pairs", "mean_a", "mean_b", "mean_diff", "ci_low", "ci_high", "p_value",
             "a_wins", "ties", "b_wins")
"""Keys of :func:`paired_stats`."""


# ---------------------------------------------------------------------------- statistics
def bootstrap_mean_ci(
    diffs: np.ndarray,
    resamples: int = BOOTSTRAP_RESAMPLES,
    seed: int = BOOTSTRAP_SEED,
    level: float = CI_LEVEL,
) -> tuple[float, float] | None:
    """Percentile-bootstrap CI ``(low, high)`` of the mean of ``diffs`` ``(n,)``.

    The report's bootstrap (:func:`~.statistics.bootstrap_ci`, ``default_rng(seed)``);
    None when ``n < 2`` or a bound is not finite.
    """
    d = np.asarray(diffs, dtype=np.float64).reshape(-1)
    if d.size < 2:
        return None
    low, high = bootstrap_ci(d, resamples=resamples, seed=seed, level=level)
    if not (math.isfinite(low) and math.isfinite(high)):
        return None
    return low, high


def wilcoxon_p(diffs: np.ndarray) -> float | None:
    """Two-sided Wilcoxon signed-rank p-value of ``diffs`` ``(n,)`` (scipy's defaults).

    1.0 when every difference is 0; None when ``n < 2`` or scipy gives no number.
    """
    d = np.asarray(diffs, dtype=np.float64).reshape(-1)
    if d.size < 2:
        return None
    if not np.any(d != 0):
        return 1.0
    try:
        with warnings.catch_warnings():  # small-sample / tie notes from scipy: not errors
            warnings.simplefilter("ignore")
            from scipy import stats

            p = float(stats.wilcoxon(d, alternative="two-sided").pvalue)
    except ValueError:
        return None
    return p if math.isfinite(p) else None


def paired_stats(a: Sequence[float] | np.ndarray,
                 b: Sequence[float] | np.ndarray) -> dict[str, Any]:
    """The comparison figures (``STAT_KEYS``) of aligned samples ``a``, ``b`` ``(n,)``.

    Pair i is ``(a[i], b[i])``; differences are ``a - b``. ``n`` must be >= 1.
    """
    x = np.asarray(a, dtype=np.float64).reshape(-1)
    y = np.asarray(b, dtype=np.float64).reshape(-1)
    if x.shape != y.shape:
        raise ValueError(f"paired samples differ in length ({x.size} vs {y.size})")
    if x.size == 0:
        raise ValueError("no pairs to compare")
    d = x - y
    ci = bootstrap_mean_ci(d)
    return {
        "n_pairs": int(d.size),
        "mean_a": float(x.mean()),
        "mean_b": float(y.mean()),
        "mean_diff": float(d.mean()),
        "ci_low": None if ci is None else ci[0],
        "ci_high": None if ci is None else ci[1],
        "p_value": wilcoxon_p(d),
        "a_wins": float(np.mean(d > 0)),
        "ties": float(np.mean(d == 0)),
        "b_wins": float(np.mean(d < 0)),
    }


# ---------------------------------------------------------------------------- runs
def finished_counts(registry: Registry) -> dict[str, int]:
    """Finished episodes (``episodes`` rows) per run id."""
    return {r["run_id"]: int(r["n"]) for r in registry.db.query(
        "SELECT run_id, COUNT(*) AS n FROM episodes GROUP BY run_id")}


def resolve_label(registry: Registry, label: str) -> dict[str, Any]:
    """The eval run a label stands for: the most finished episodes, ties to the latest.

    UserError naming the label and a few known labels when no eval run has it.
    """
    runs = eval_runs(registry)  # oldest first (started_at, then insertion order)
    with_label = [r for r in runs if r["label"] == label]
    if not with_label:
        known = sorted({r["label"] for r in runs if r["label"]})
        shown = ", ".join(repr(k) for k in known[:KNOWN_LABELS_SHOWN]) or "none"
        if len(known) > KNOWN_LABELS_SHOWN:
            shown += f", ... ({len(known)} in all)"
        raise UserError(f"no eval run labelled {label!r} in {registry.path} "
                        f"(labels: {shown})")
    counts = finished_counts(registry)
    best = with_label[0]
    for run in with_label[1:]:  # later runs win ties
        if counts.get(run["run_id"], 0) >= counts.get(best["run_id"], 0):
            best = run
    return best


def resolve_run(registry: Registry, name: str) -> dict[str, Any]:
    """The eval run ``name`` stands for: the run with that id where there is one, else the
    run ``resolve_label`` takes for it as a label (the benchmarks' ``--label``, which takes
    either). UserError as ``resolve_label``'s when it is neither."""
    run = registry.get_run(name)
    if run is not None and run["command"] == "eval":
        return run
    return resolve_label(registry, name)


def select_pair(registry: Registry, labels: Sequence[str] = (),
                run_ids: Sequence[str] = ()) -> tuple[dict[str, Any], dict[str, Any]]:
    """The two eval runs (A, B) named by exactly two labels or exactly two run ids."""
    labels, run_ids = list(labels), list(run_ids)
    if labels and run_ids:
        raise UserError("give two --label or two --run, not both (A and B would be "
                        "ambiguous)")
    names = labels or run_ids
    if len(names) != 2:
        what = "--run" if run_ids else "--label"
        raise UserError(f"compare needs exactly two runs: give {what} twice "
                        f"(got {len(names)})")
    if labels:
        run_a, run_b = (resolve_label(registry, lab) for lab in labels)
    else:
        run_a, run_b = (get_eval_run(registry, rid) for rid in run_ids)
    if run_a["run_id"] == run_b["run_id"]:
        raise UserError(f"both sides are the same run {run_a['run_id']}; compare two "
                        "different runs")
    return run_a, run_b


def run_seed(registry: Registry, run: dict[str, Any]) -> int | None:
    """The run's seed: its config's ``"seed"``, else the one ``episodes.seed`` it records."""
    try:
        cfg = json.loads(run["config"] or "{}")
    except json.JSONDecodeError:
        cfg = {}
    if isinstance(cfg, dict) and cfg.get("seed") is not None:
        return int(cfg["seed"])
    seeds = [r["seed"] for r in registry.db.query(
        "SELECT DISTINCT seed FROM episodes WHERE run_id = ?", [run["run_id"]])]
    return int(seeds[0]) if len(seeds) == 1 else None


def _name(run: dict[str, Any]) -> str:
    return f"{run['label']!r} (run {run['run_id']})" if run["label"] else f"run {run['run_id']}"


def compare_runs(registry: Registry, run_a: dict[str, Any], run_b: dict[str, Any],
                 metric: str = "score") -> dict[str, Any]:
    """The paired comparison (``RESULT_KEYS``) of eval runs A and B on ``metric``.

    UserError for an unknown metric, different or unknown seeds, or no common episode.
    """
    if metric not in METRICS:
        raise UserError(f"--metric must be one of {', '.join(METRICS)} (got {metric!r})")
    seed_a, seed_b = run_seed(registry, run_a), run_seed(registry, run_b)
    if seed_a is None or seed_b is None:
        missing = run_a if seed_a is None else run_b
        raise UserError(f"{_name(missing)} records no seed; its episodes cannot be paired")
    if seed_a != seed_b:
        raise UserError(f"the runs have different seeds ({_name(run_a)}: {seed_a}, "
                        f"{_name(run_b)}: {seed_b}), so their episodes saw different "
                        "pieces; compare runs of one seed")
    eps_a = episode_metrics_frame(registry, run_a["run_id"])
    eps_b = episode_metrics_frame(registry, run_b["run_id"])
    paired = eps_a[["episode", metric]].merge(eps_b[["episode", metric]], on="episode",
                                              suffixes=("_a", "_b")).sort_values("episode")
    if paired.empty:
        raise UserError(f"{_name(run_a)} ({len(eps_a)} episodes) and {_name(run_b)} "
                        f"({len(eps_b)} episodes) have no finished episode in common")
    figures = paired_stats(paired[f"{metric}_a"].to_numpy(dtype=np.float64),
                           paired[f"{metric}_b"].to_numpy(dtype=np.float64))
    result = {
        "label_a": run_a["label"], "label_b": run_b["label"],
        "run_a": run_a["run_id"], "run_b": run_b["run_id"],
        "metric": metric, "seed": seed_a,
        "episodes_a": int(len(eps_a)), "episodes_b": int(len(eps_b)),
        "ci_level": CI_LEVEL, "ci_method": CI_METHOD,
        **figures,
    }
    return {k: result[k] for k in RESULT_KEYS}


# ---------------------------------------------------------------------------- output
def _num(value: float | None, spec: str = ".2f") -> str:
    return "—" if value is None else format(value, spec)


def _cell(text: Any) -> str:
    return str(text).replace("|", "\\|")


def format_comparison(result: dict[str, Any], fmt: str = "markdown") -> str:
    """``result`` of :func:`compare_runs` as ``markdown`` (a table and notes) or ``json``."""
    if fmt not in FORMATS:
        raise UserError(f"--format must be one of {', '.join(FORMATS)} (got {fmt!r})")
    if fmt == "json":
        return json.dumps(result, indent=2) + "\n"
    a = result["label_a"] or result["run_a"]
    b = result["label_b"] or result["run_b"]
    level = round(100 * result["ci_level"])
    ci = ("—" if result["ci_low"] is None
          else f"[{_num(result['ci_low'])}, {_num(result['ci_high'])}]")
    lines = [
        f"Paired comparison of episode {result['metric']}, seed {result['seed']}: "
        f"A = {_cell(a)} (run {result['run_a']}), B = {_cell(b)} (run {result['run_b']})",
        "",
        f"| pairs | mean A | mean B | mean diff (A - B) | {level}% CI (paired bootstrap) "
        "| Wilcoxon p | A wins | ties |",
        "|---:|---:|---:|---:|---:|---:|---:|---:|",
        f"| {result['n_pairs']} | {_num(result['mean_a'])} | {_num(result['mean_b'])} "
        f"| {_num(result['mean_diff'])} | {ci} | {_num(result['p_value'], '.4g')} "
        f"| {100 * result['a_wins']:.1f}% | {100 * result['ties']:.1f}% |",
    ]
    notes = []
    if result["episodes_a"] != result["n_pairs"] or result["episodes_b"] != result["n_pairs"]:
        notes.append(f"Only episodes both runs finished are paired (A has "
                     f"{result['episodes_a']}, B has {result['episodes_b']}).")
    if result["ci_low"] is None:
        notes.append("No confidence interval: the bootstrap needs at least 2 pairs.")
    if result["p_value"] is None:
        notes.append("No p-value: the Wilcoxon signed-rank test needs at least 2 pairs."
                     if result["n_pairs"] < 2 else "No p-value: scipy's Wilcoxon test gave "
                     "no number for these differences.")
    if notes:
        lines += [""] + notes
    return "\n".join(lines) + "\n"
