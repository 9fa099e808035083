"""Policy improvement as commands: the planner's own games train the next value.

One round ``r`` of ``difftetris improve``:

* round 0 plays the base planner (``--base-rerank``, the shipped score planner by
  default) for ``episodes`` games: the first data;
* round r >= 1 fits V_r (``train-value``) on the games of every earlier round, then plays
  the planner with ``--rerank value --value V_r`` for ``episodes`` games.

Every round's games are an ordinary eval run labelled ``{prefix} round {r}`` (so
``--backend ray`` plays them on a cluster unchanged, and ``report``/``compare`` read
them), its value fit an ordinary ``train-value`` run, and the round itself an
``improve`` run whose config names both runs, the value checkpoint and its sha256.
A round that was interrupted is resumed by the next call (its eval run continues);
rounds already complete are never replayed. All rounds play the same seed, so rounds
compare paired, on the same pieces.
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass, replace
from pathlib import Path
from typing import Any

from ..errors import UserError, check_int
from ..planning.value.training import ValueTrainConfig
from ..runs.registry import Registry, check_db_path, sha256_file
from ..runs.value_data import run_train_value
from .config import EvalConfig
from .runner import evaluate

ROUND_LABEL = "{prefix} round {round}"


@dataclass
class ImproveConfig:
    """What ``difftetris improve`` plays and fits (the eval options shared by all rounds
    are in ``eval``; ``base_rerank``/``base_tail`` are round 0's)."""

    rounds: int = 1
    prefix: str = "improve"
    out_dir: str = "data/improve"
    base_rerank: str = "score"
    base_tail: str = "expectimax"
    base_H: int = 2
    base_run: str | None = None
    """An eval run already in the registry to stand as round 0 (its finished games are the
    first data) instead of playing the base planner; it is relabelled nothing: the
    ``improve`` run of round 0 names it."""
    value: ValueTrainConfig | None = None

    def validate(self) -> None:
        check_int("rounds", self.rounds, 1, 1000)
        if not self.prefix.strip():
            raise UserError("--prefix must not be empty")


def round_runs(registry: Registry, prefix: str) -> dict[int, dict[str, Any]]:
    """The eval runs of every round of ``prefix`` in the registry, by round: the runs
    labelled ``PREFIX round r``, and an adopted round 0 (``--base-run``) named by the
    ``improve`` run of round 0."""
    out = {}
    for row in registry.runs("improve"):
        cfg = json.loads(row["config"])
        if cfg.get("round") == 0 and cfg.get("prefix") == prefix and cfg.get("adopted"):
            run = registry.get_run(cfg["eval_run"])
            if run is not None:
                out[0] = run | {"status": "complete"}  # its finished games are the data
    for row in registry.runs("eval"):
        label = row["label"] or ""
        head = f"{prefix} round "
        if label.startswith(head) and label[len(head):].isdigit():
            out[int(label[len(head):])] = row
    return out


def _round_eval(cfg: ImproveConfig, base: EvalConfig, r: int, value: str | None) -> EvalConfig:
    label = ROUND_LABEL.format(prefix=cfg.prefix, round=r)
    if r == 0:
        return replace(base, rerank=cfg.base_rerank, tail=cfg.base_tail, H=cfg.base_H,
                       value=None, label=label)
    return replace(base, rerank="value", tail="survival", value=value, label=label)


def improve(cfg: ImproveConfig, base: EvalConfig, db: str) -> list[dict[str, Any]]:
    """Play ``cfg.rounds`` more rounds in the registry ``db``; one summary per round."""
    cfg.validate()
    check_db_path(db)
    vcfg = cfg.value or ValueTrainConfig()
    Path(cfg.out_dir).mkdir(parents=True, exist_ok=True)
    summaries = []
    for _ in range(cfg.rounds):
        with Registry(db) as registry:
            rounds = round_runs(registry, cfg.prefix)
        complete = sorted(r for r, row in rounds.items() if row["status"] == "complete")
        pending = sorted(r for r, row in rounds.items() if row["status"] != "complete")
        r = pending[0] if pending else (max(complete) + 1 if complete else 0)
        summaries.append(_one_round(cfg, vcfg, base, db, r, rounds, complete))
    return summaries


def _adopt(cfg: ImproveConfig, db: str) -> dict[str, Any]:
    """Round 0 from an eval run already played (``--base-run``)."""
    from .runner import summarize_run

    with Registry(db, create=False) as registry:
        run = registry.get_run(cfg.base_run)
        if run is None:  # a label names its latest eval run
            labelled = [r for r in registry.runs("eval") if r["label"] == cfg.base_run]
            run = labelled[-1] if labelled else None
        if run is None or run["command"] != "eval":
            raise UserError(f"--base-run {cfg.base_run}: no eval run with that id or label "
                            f"in {db}")
        summary = summarize_run(registry, run["run_id"])
        if not summary["episodes"]:
            raise UserError(f"--base-run {cfg.base_run} has no finished episode")
        record = {"round": 0, "prefix": cfg.prefix, "adopted": True,
                  "eval_run": run["run_id"], "label": run["label"], "value": None,
                  "value_sha256": None, "train_run": None, "value_options": None}
    with Registry(db) as registry:
        run_id = registry.start_run("improve", record, label=f"{cfg.prefix} round 0")
        registry.set_status(run_id, "complete")
    return {"round": 0, "improve_run": run_id, **{k: summary[k] for k in (
        "run_id", "episodes", "mean_score", "pct_at_cap", "ms_per_decision")},
        "value": None, "value_sha256": None, "val_rmse": None}


def _one_round(cfg: ImproveConfig, vcfg: ValueTrainConfig, base: EvalConfig, db: str, r: int,
               rounds: dict[int, dict[str, Any]], complete: list[int]) -> dict[str, Any]:
    value_path, train = None, None
    if r == 0 and cfg.base_run is not None:
        return _adopt(cfg, db)
    if r in rounds:  # an interrupted round: continue its games with its own value
        stored = EvalConfig.from_dict(json.loads(rounds[r]["config"]))
        summary = evaluate(replace(base, label=stored.label), db, resume=rounds[r]["run_id"])
        value_path = stored.value
    else:
        if r > 0:
            earlier = [q for q in complete if q < r]
            if not earlier:
                raise UserError(f"round {r} needs the games of an earlier round")
            sources = [(db, rounds[q]["run_id"]) for q in earlier]
            value_path = str(Path(cfg.out_dir) / f"{cfg.prefix.replace(' ', '_')}_value_r{r}"
                                                 ".safetensors")
            train, _, _ = run_train_value(vcfg, sources, value_path, db)
        summary = evaluate(_round_eval(cfg, base, r, value_path), db)
    record = {"round": r, "prefix": cfg.prefix, "eval_run": summary["run_id"],
              "label": ROUND_LABEL.format(
        prefix=cfg.prefix, round=r), "value": value_path,
        "value_sha256": sha256_file(value_path) if value_path else None,
        "train_run": train["run_id"] if train else None,
        "value_options": vcfg.to_dict() if r > 0 else None,
        "base": asdict(base) | {"label": None}}
    with Registry(db) as registry:
        run_id = registry.start_run("improve", record, label=f"{cfg.prefix} round {r}")
        registry.set_status(run_id, "complete")
    return {"round": r, "improve_run": run_id, **{k: summary[k] for k in (
        "run_id", "episodes", "mean_score", "pct_at_cap", "ms_per_decision")},
        "value": value_path, "value_sha256": record["value_sha256"],
        "val_rmse": train["val_rmse"] if train else None}
