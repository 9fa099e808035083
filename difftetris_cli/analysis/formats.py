"""The report's output formats: markdown, csv, latex and json, for the table and the
regret analysis."""

from __future__ import annotations

import json
import math
import re
from collections.abc import Sequence
from typing import Any

import numpy as np
import pandas as pd

from ..errors import UserError
from .table import PAPER_KEYS, PAPER_LABELS, PAPER_TABLE1, REGRET_KEYS, ROW_KEYS, with_paper

FORMATS = ("markdown", "csv", "latex", "json")


# ---------------------------------------------------------------------------- formatting
def _missing(v: Any) -> bool:
    return v is None or (isinstance(v, float) and not math.isfinite(v))


def fmt_number(v: Any, digits: int, suffix: str = "") -> str:
    """``v`` with ``digits`` decimals and ``suffix``; an em dash for None or NaN."""
    return "—" if _missing(v) else f"{v:.{digits}f}{suffix}"


_f = fmt_number


def _ms(v: Any) -> str:
    if _missing(v):
        return "—"
    return f"{v:.0f}" if v >= 100 else f"{v:.1f}" if v >= 10 else f"{v:.2f}"


def _text(v: Any) -> str:
    return "—" if _missing(v) else str(v)


TABLE_HEADERS = (
    "Configuration", "Constraint", "Rerank", "H", "K", "Mean", "Med.", "Steps", "%>0",
    "ms/dec", "Mask%", "Regret (mean / p90)",
    "Regret>10 %", "Lat-norm", "95% CI", "IQM", "Pts/line", "Tetris%", "At cap", "Episodes",
)
"""Markdown / LaTeX headers: the paper's twelve, then ours."""


def _table_cells(r: dict[str, Any], name: str) -> list[str]:
    regret = ("—" if _missing(r["regret_mean"])
              else f"{r['regret_mean']:.2f} / {_f(r['regret_p90'], 1)}")
    ci = ("—" if _missing(r["ci_low"])
          else f"[{r['ci_low']:.2f}, {r['ci_high']:.2f}]")
    return [
        name, _text(r["constraint"]), _text(r["rerank"]), _text(r["H"]), _text(r["K"]),
        _f(r["mean"], 2), _f(r["median"], 1), _f(r["steps"], 1), _f(r["pct_pos"], 0, "%"),
        _ms(r["ms_per_decision"]), _f(r["mask_pct"], 1, "%"), regret,
        _f(r["regret_gt10_pct"], 1, "%"), _f(r["lat_norm"], 3), ci, _f(r["iqm"], 2),
        _f(r["points_per_line"], 2),
        _f(None if _missing(r["tetris_share"]) else 100.0 * r["tetris_share"], 0, "%"),
        _f(r["pct_at_cap"], 0, "%"), _text(r["episodes"]),
    ]


def display_name(r: dict[str, Any]) -> str:
    """A row's Configuration: its label, or its run id when unlabelled."""
    return r["label"] or (r["run_id"] or "—")


def _display_rows(rows: Sequence[dict[str, Any]], compare_paper: bool) -> list[list[str]]:
    """Cells of every displayed row; with ``compare_paper`` our rows of each paper label
    are followed by one row of the paper's figures (labelled ``<label> (paper)``)."""
    if not compare_paper:
        return [_table_cells(r, display_name(r)) for r in rows]
    out: list[list[str]] = []
    merged = with_paper(rows)
    for label in PAPER_LABELS:
        out += [_table_cells(r, display_name(r)) for r in merged if r["label"] == label]
        out.append(_table_cells(PAPER_TABLE1[label], f"{label} (paper)"))
    out += [_table_cells(r, display_name(r)) for r in merged if r["label"] not in PAPER_LABELS]
    return out


def _markdown(headers: Sequence[str], cells: Sequence[Sequence[str]], left: int) -> str:
    def esc(s: str) -> str:
        return s.replace("|", "\\|")

    lines = ["| " + " | ".join(esc(h) for h in headers) + " |",
             "|" + "|".join(":---" if i < left else "---:" for i in range(len(headers))) + "|"]
    lines += ["| " + " | ".join(esc(c) for c in row) + " |" for row in cells]
    return "\n".join(lines) + "\n"


_LATEX_ESCAPES = {"\\": r"\textbackslash{}", "&": r"\&", "%": r"\%", "$": r"\$", "#": r"\#",
                  "_": r"\_", "{": r"\{", "}": r"\}", "~": r"\textasciitilde{}",
                  "^": r"\textasciicircum{}", "—": "--"}


def latex_escape(s: str) -> str:
    """Escape LaTeX specials; ``(K=16)`` becomes ``($K$=16)`` as in the paper."""
    out = "".join(_LATEX_ESCAPES.get(ch, ch) for ch in s)
    return re.sub(r"\((H|K)=", r"($\1$=", out)


def _latex(headers: Sequence[str], cells: Sequence[Sequence[str]], left: int,
           caption: str) -> str:
    spec = "l" * left + "c" * (len(headers) - left)
    head = [latex_escape(h) for h in headers]
    head = ["$H$" if h == "H" else "$K$" if h == "K" else h for h in head]
    lines = [
        r"\begin{table*}[t]",
        r"\caption{" + latex_escape(caption) + "}",
        r"\centering",
        r"\resizebox{\textwidth}{!}{%",
        r"\begin{tabular}{" + spec + "}",
        r"\toprule",
        " & ".join(head) + r" \\",
        r"\midrule",
    ]
    lines += [" & ".join(latex_escape(c) for c in row) + r" \\" for row in cells]
    lines += [r"\bottomrule", r"\end{tabular}}", r"\end{table*}"]
    return "\n".join(lines) + "\n"


def _jsonable(v: Any) -> Any:
    if isinstance(v, float | np.floating):
        return float(v) if math.isfinite(v) else None
    if isinstance(v, np.integer):
        return int(v)
    return v


def _records(rows: Sequence[dict[str, Any]]) -> list[dict[str, Any]]:
    return [{k: _jsonable(v) for k, v in r.items()} for r in rows]


def _csv(rows: Sequence[dict[str, Any]], keys: Sequence[str]) -> str:
    frame = pd.DataFrame(_records(rows), columns=list(keys))
    return frame.to_csv(index=False)


def format_table(rows: Sequence[dict[str, Any]], fmt: str = "markdown",
                 compare_paper: bool = False) -> str:
    """The report in ``fmt`` (markdown, csv, latex, json)."""
    if fmt not in FORMATS:
        raise UserError(f"--format must be one of {', '.join(FORMATS)} (got {fmt!r})")
    if fmt in ("json", "csv"):
        data = with_paper(rows) if compare_paper else list(rows)
        keys = list(ROW_KEYS) + ([f"paper_{k}" for k in PAPER_KEYS] if compare_paper else [])
        if fmt == "csv":
            return _csv(data, keys)
        return json.dumps([{k: r.get(k) for k in keys} for r in _records(data)], indent=2) + "\n"
    cells = _display_rows(rows, compare_paper)
    if fmt == "markdown":
        return _markdown(TABLE_HEADERS, cells, left=3)
    caption = ("Evaluation results computed from the run registry (DiffTetris)."
               + (" Rows marked (paper) are the paper's published Table 1." if compare_paper
                  else ""))
    return _latex(TABLE_HEADERS, cells, left=3, caption=caption)


REGRET_HEADERS = (
    "Configuration", "Run", "Decisions", "Mean", "p50", "p90", "p99", "Max", "Regret>0 %",
    "Regret>10 %", "Q1", "Q2", "Q3", "Q4", "Spearman (critic, rollout)", "Decisions (rho)",
)


def format_regret(rows: Sequence[dict[str, Any]], fmt: str = "markdown") -> str:
    """The regret analysis in ``fmt``."""
    if fmt not in FORMATS:
        raise UserError(f"--format must be one of {', '.join(FORMATS)} (got {fmt!r})")
    if fmt == "csv":
        return _csv(rows, REGRET_KEYS)
    if fmt == "json":
        return json.dumps(_records(rows), indent=2) + "\n"
    cells = [[
        display_name(r), r["run_id"], str(r["decisions"]), _f(r["mean"], 2), _f(r["p50"], 2),
        _f(r["p90"], 2), _f(r["p99"], 2), _f(r["max"], 2), _f(r["pct_gt0"], 1, "%"),
        _f(r["pct_gt10"], 1, "%"), _f(r["q1_mean"], 2), _f(r["q2_mean"], 2),
        _f(r["q3_mean"], 2), _f(r["q4_mean"], 2), _f(r["spearman_mean"], 3),
        str(r["spearman_decisions"]),
    ] for r in rows]
    if fmt == "markdown":
        return _markdown(REGRET_HEADERS, cells, left=2)
    return _latex(REGRET_HEADERS, cells, left=2,
                  caption="Decision regret (max rollout score minus the chosen candidate's) "
                  "by run; Q1-Q4: mean regret by episode-progress quartile.")
