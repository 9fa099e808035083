"""``difftetris compare``: a paired comparison of two eval runs (same seed, same pieces).

Thin: parse the options, open the existing registry (nothing is written to it), call
:mod:`difftetris_cli.analysis.compare`, print. The definitions are in that module.
"""

from __future__ import annotations

import typer

from ..analysis.compare import FORMATS, METRICS
from .app import DEFAULT_DB, _choice, app

READ_DB_HELP = "Run registry (SQLite) to read."


@app.command("compare")
def compare_cmd(
    label: list[str] = typer.Option(None, "--label", help="Give twice: runs A and B by "
                                    "label (of several eval runs with the label, the one "
                                    "with the most finished episodes; ties: the latest)."),
    run: list[str] = typer.Option(None, "--run", help="Give twice instead of --label: "
                                  "eval runs A and B by id."),
    metric: str = typer.Option(METRICS[0], help="Episode figure compared: score or steps."),
    format: str = typer.Option(FORMATS[0], "--format", help="Output format: markdown or "
                               "json."),
    db: str = typer.Option(DEFAULT_DB, help=READ_DB_HELP),
) -> None:
    """Compare two eval runs of one seed episode by episode (episode i of each saw the
    same pieces): mean of A and B, mean difference A - B with its 95% paired
    (percentile) bootstrap CI, the Wilcoxon signed-rank p-value, and the share of
    pairs A wins and ties. Only episodes both runs finished are paired.
    """
    from ..analysis import compare as C
    from ..runs.registry import Registry

    _choice("--metric", metric, C.METRICS)
    _choice("--format", format, C.FORMATS)
    with Registry(db, create=False) as registry:
        run_a, run_b = C.select_pair(registry, labels=label or (), run_ids=run or ())
        result = C.compare_runs(registry, run_a, run_b, metric=metric)
    typer.echo(C.format_comparison(result, format), nl=False)
