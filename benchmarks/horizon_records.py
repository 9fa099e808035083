"""Where the imagined future and the real one part, per run: the recorded plans lined up
with the decisions really played (``analysis.plans``), one markdown row per eval run.

    .venv/bin/python benchmarks/horizon_records.py --db data/horizon.db

Columns: the run's label and H, its mean score, the placements of a plan really played
before the first that differs, the share of plans played to their end, the share of the
imagined pieces that came, the points a plan expects over its placements, the points
really made over the same placements, and their difference (the tail's optimism).
"""

from __future__ import annotations

import argparse

from difftetris_cli.analysis.plans import plan_reality, plan_summary
from difftetris_cli.runs.registry import Registry


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--db", required=True)
    ap.add_argument("--label", action="append", default=[], help="only these labels")
    args = ap.parse_args()
    print("| run | H | mean score | followed | to the end | pieces right | imagined pts "
          "| real pts | optimism |")
    print("|---|---|---|---|---|---|---|---|---|")
    with Registry(args.db, create=False) as registry:
        for run in registry.runs("eval"):
            if args.label and run["label"] not in args.label:
                continue
            s = plan_summary(plan_reality(registry, run["run_id"]))
            if not s:
                continue
            (mean,) = next(iter(registry.db.execute(
                "SELECT AVG(score) FROM episodes WHERE run_id = ?", [run["run_id"]])))
            right = "—" if s["pieces_right"] != s["pieces_right"] else f"{s['pieces_right']:.0%}"
            print(f"| {run['label']} | {s['H']} | {mean or 0:,.0f} | {s['followed']:.2f} | "
                  f"{s['followed_to_end']:.0%} | {right} | {s['imagined_points']:.2f} | "
                  f"{s['real_points']:.2f} | {s['optimism']:+.2f} |")


if __name__ == "__main__":
    main()
