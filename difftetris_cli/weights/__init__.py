"""Shipped checkpoints (trained by ``make denoiser dqn``) and how names resolve to them.

``--denoiser`` and ``--dqn`` take a shipped name or a path: ``v1`` is the paper's
PlanDenoiser (``denoiser.safetensors``), ``v2`` the piece-aware causal planner model
(``denoiser_v2.safetensors``), ``tetris`` the causal model fine-tuned on the score-seeking
teacher (``denoiser_tetris.safetensors``), ``dqn`` the critic, ``points`` a critic of the
game's points that learned beside the score-seeking teacher's steps
(``dqn_points.safetensors``), ``value`` the learned value of the future
(``value.safetensors``, ``--rerank value``). Every file has a JSON sidecar (same stem) with
its training options, run id and dataset sha256; the sidecars written since checkpoints
stopped holding timings and paths also hold the tensors' sha256 and the machine
(docs/reproduction.md §9). The shipped files keep the bytes every stored run names them by
(docs/design.md, "Checkpoint bytes").
"""

from __future__ import annotations

import hashlib
import os
from collections.abc import Callable
from pathlib import Path

HERE = Path(__file__).resolve().parent
DENOISERS = {"v1": HERE / "denoiser.safetensors", "v2": HERE / "denoiser_v2.safetensors",
             "tetris": HERE / "denoiser_tetris.safetensors"}
CRITICS = {"dqn": HERE / "dqn.safetensors", "points": HERE / "dqn_points.safetensors"}
DEFAULT_DENOISER = "v2"
"""The denoiser ``eval`` uses without ``--denoiser``: v2, the stronger and faster one
(docs/reproduction.md §6). The paper's rows and ``bench`` pin v1."""
BENCH_DENOISER = "v1"
"""``bench``'s default: the paper's denoiser, whose speed grid docs/reproduction.md §5
tracks (``--denoiser v2`` times v2)."""
DEFAULT_DQN = "dqn"
VALUES: dict[str, Path] = {"value": HERE / "value.safetensors"}
"""Shipped value models (``--value NAME``; ``--rerank value``), by name: ``value`` is V
fitted on the score planner's games (``make value-data value``; docs/horizon.md)."""
DEFAULT_VALUE = "value"


def _table(kind: str) -> dict[str, Path]:
    return {"denoiser": DENOISERS, "value": VALUES}.get(kind, CRITICS)


def resolve(name_or_path: str | None, kind: str) -> str:
    """The file of a shipped name (or the default when None), else the path itself."""
    table = _table(kind)
    if name_or_path is None:
        name_or_path = {"denoiser": DEFAULT_DENOISER, "dqn": DEFAULT_DQN,
                        "value": DEFAULT_VALUE}[kind]
    if name_or_path in table:
        return str(table[name_or_path])
    return str(name_or_path)


def shipped_path(name_or_path: str, kind: str) -> bool:
    """Whether ``name_or_path`` is one of the shipped checkpoints (by name or location)."""
    if name_or_path in _table(kind):
        return True
    try:
        here = Path(name_or_path).resolve()
    except (OSError, ValueError):
        return False
    return any(here == p for p in _table(kind).values())


def shipped_with_sha256(digest: str | None, kind: str,
                        sha256: Callable[[str], str]) -> str | None:
    """The shipped name whose file has ``digest``, if any."""
    for name, path in _table(kind).items():
        if digest and path.is_file() and sha256(str(path)) == digest:
            return name
    return None


_SHA256: dict[tuple[str, int, float], str] = {}


def file_sha256(path: str | os.PathLike) -> str:
    """The sha256 of a file's bytes (read in 1 MiB blocks), hex."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def sha256(path: str | Path) -> str:
    """``file_sha256``, remembered per (path, size, mtime) within the process (for the
    shipped files, which lookups by digest hash again and again)."""
    p = Path(path)
    st = p.stat()
    key = (str(p.resolve()), st.st_size, st.st_mtime)
    if key not in _SHA256:
        _SHA256[key] = file_sha256(p)
    return _SHA256[key]
