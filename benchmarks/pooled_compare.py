"""Paired comparison pooled over seeds: each ``--pair "A|B"`` names two runs of one seed
(run ids, or labels resolved as ``difftetris compare`` resolves them); their episodes
are paired by episode index, the pairs of every ``--pair`` are pooled, and
``analysis.compare.paired_stats`` gives the mean difference, its 95% paired bootstrap CI,
the Wilcoxon p and the win shares, per pair and pooled.

    .venv/bin/python benchmarks/pooled_compare.py --db data/horizon.db \\
        --pair "Rollout (H=4, M=4), 20 episodes|Teacher (tetris), 20 episodes" \\
        --pair "Rollout (H=4, M=4), seed 1, 20 episodes|Teacher (tetris), seed 1, 20 episodes"
"""

from __future__ import annotations

import argparse
import json

from difftetris_cli.analysis.compare import paired_stats, resolve_run
from difftetris_cli.analysis.table import episodes_frame
from difftetris_cli.runs.registry import Registry


def _episodes(registry: Registry, label: str) -> dict[int, tuple[float, bool]]:
    """Episode index -> (score, ended before the cap) of the run with that id, or the run
    ``compare`` takes for the label (``resolve_run``)."""
    eps = episodes_frame(registry, resolve_run(registry, label)["run_id"])
    return {int(e): (float(s), t != "max_steps")
            for e, s, t in zip(eps["episode"], eps["score"], eps["termination"], strict=True)}


def _row(name: str, a: list[float], b: list[float], deaths: tuple[int, int]
         ) -> dict[str, object]:
    s = paired_stats(a, b)
    return {"pairs": name, "n": s["n_pairs"], "deaths_a_b": list(deaths),
            "mean_a": round(s["mean_a"], 1),
            "mean_b": round(s["mean_b"], 1), "diff": round(s["mean_diff"], 1),
            "ci": [round(s["ci_low"], 1), round(s["ci_high"], 1)],
            "wilcoxon_p": None if s["p_value"] is None else round(s["p_value"], 4),
            "a_wins": round(s["a_wins"], 3)}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--db", required=True)
    ap.add_argument("--pair", action="append", required=True, help='"LABEL A|LABEL B"')
    args = ap.parse_args()
    all_a: list[float] = []
    all_b: list[float] = []
    dead = [0, 0]
    with Registry(args.db, create=False) as registry:
        for pair in args.pair:
            la, lb = pair.split("|")
            a, b = _episodes(registry, la), _episodes(registry, lb)
            common = sorted(set(a) & set(b))
            xa, xb = [a[e][0] for e in common], [b[e][0] for e in common]
            d = (sum(a[e][1] for e in common), sum(b[e][1] for e in common))
            dead = [dead[0] + d[0], dead[1] + d[1]]
            all_a += xa
            all_b += xb
            print(json.dumps(_row(pair, xa, xb, d)))
    print(json.dumps(_row("pooled", all_a, all_b, (dead[0], dead[1]))))


if __name__ == "__main__":
    main()
