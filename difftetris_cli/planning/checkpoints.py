"""One checkpoint format for every network of the planner (the denoisers and the critic).

A checkpoint is a safetensors file whose header metadata describes it (nanoGPT's
``model_args`` idea, without pickle): ``kind`` (``denoiser`` or ``dqn``), ``format`` (the
architecture's format tag), ``config`` (the architecture dataclass as JSON) and ``train``
(the training options). ``load_*`` rebuild the network from the file alone.

Writes are atomic (a temporary file, then ``os.replace``) and canonical (the header's
keys sorted), and ``train`` holds only what made the weights (``reproducible_train``): no
timings, run ids or output path, and input paths relative to the working directory or
as the file's sha256. So one training run writes one sha256 wherever and however fast it
ran; the timings and the paths as typed are the registry's and the sidecar's.
Reads refuse, with one line, a missing or corrupt file, a file of another kind or
format, a config with keys the dataclass does not know, and weights that do not fit.
"""

from __future__ import annotations

import json
import os
from collections.abc import Callable
from dataclasses import fields
from pathlib import Path, PurePosixPath
from typing import Any, TypeVar

from torch import nn

from .base import PlanningError

KIND_TITLES = {"denoiser": "DiffTetris denoiser", "dqn": "DQN critic",
               "value": "DiffTetris value model"}
"""How a refusal names the kind of checkpoint that was expected."""
HINTS = {"denoiser": "train one with `difftetris train-denoiser` or pass --denoiser PATH",
         "dqn": "train one with `difftetris train-dqn` or pass --dqn PATH",
         "value": "train one with `difftetris train-value` or pass --value PATH"}
WHAT = {"denoiser": "denoiser", "dqn": "critic", "value": "value model"}
"""How messages name a checkpoint of each kind."""

C = TypeVar("C")


class TupleFieldsConfig:
    """A mixin for an architecture dataclass stored as JSON in a checkpoint: ``to_dict``
    writes its int-tuple fields (``TUPLE_FIELDS``) as lists, ``from_dict`` reads them back
    as tuples and refuses a field the dataclass does not know (``ValueError``)."""

    TUPLE_FIELDS: tuple[str, ...] = ()

    def to_dict(self) -> dict[str, Any]:
        from dataclasses import asdict

        d = asdict(self)  # type: ignore[call-overload]
        for name in self.TUPLE_FIELDS:
            d[name] = list(d[name])
        return d

    @classmethod
    def from_dict(cls, d: dict[str, Any]):
        unknown = sorted(set(d) - {f.name for f in fields(cls)})  # type: ignore[arg-type]
        if unknown:
            raise ValueError(f"unknown {cls.__name__} fields {unknown}")
        d = dict(d)
        for name in cls.TUPLE_FIELDS:
            if name in d:
                d[name] = tuple(int(v) for v in d[name])
        return cls(**d)


class CheckpointError(PlanningError):
    """A checkpoint that cannot be used: missing, corrupt, foreign or mismatched."""


def canonical_header(blob: bytes) -> bytes:
    """Rewrite a safetensors blob's header with sorted keys: the library writes the
    metadata in hash order, which would give the same weights another sha256 each save."""
    n = int.from_bytes(blob[:8], "little")
    header = json.loads(blob[8:8 + n])
    text = json.dumps(header, sort_keys=True, separators=(",", ":")).encode()
    text += b" " * (-len(text) % 8)  # the format aligns the data section to 8 bytes
    return len(text).to_bytes(8, "little") + text + blob[8 + n:]


DROPPED_KEYS = ("out", "run_id")
"""``train`` entries a checkpoint never holds: where it was written and the registry's run
id (random per run); the sidecar and the registry keep them."""
PATH_KEYS = ("data", "init", "demos")
"""``train`` entries that name input files (``portable_path`` rewrites them)."""


def is_timing(key: str) -> bool:
    """A wall-clock entry (``seconds``, ``*_seconds``): the registry's, not the checkpoint's."""
    return key == "seconds" or key.endswith("_seconds")


def portable_path(value: Any) -> Any:
    """An input path as a checkpoint holds it: relative to the working directory (POSIX,
    normalised) when the file lies inside it, else ``sha256:<hex>`` of the file (a path
    outside names a machine, not the data). A shipped name (``v2``) is a relative path that
    stays as it is; anything not a string (None) is returned unchanged."""
    if not isinstance(value, str) or not value:
        return value
    here = Path.cwd().resolve()
    full = Path(os.path.abspath(value))
    try:
        return PurePosixPath(full.relative_to(here)).as_posix()
    except ValueError:
        pass
    if full.is_file():
        from ..weights import file_sha256

        return f"sha256:{file_sha256(full)}"
    return PurePosixPath(full.name).as_posix()  # neither inside nor readable: its name


def reproducible_train(train: dict[str, Any]) -> dict[str, Any]:
    """``train`` without what varies between two runs of one command on one machine: the
    timings (at any depth, e.g. each epoch's ``seconds``), ``DROPPED_KEYS``; the
    ``PATH_KEYS`` through ``portable_path``."""
    def clean(value: Any) -> Any:
        if isinstance(value, dict):
            return {k: clean(v) for k, v in value.items() if not is_timing(str(k))}
        if isinstance(value, list | tuple):
            return [clean(v) for v in value]
        return value

    out = {k: v for k, v in clean(dict(train)).items() if k not in DROPPED_KEYS}
    for key in PATH_KEYS:
        if key in out:
            out[key] = portable_path(out[key])
    return out


def tensors_sha256(path: str | os.PathLike) -> str:
    """The sha256 of a safetensors file's tensors alone (each name, dtype, shape and bytes,
    in name order), whatever its metadata: two checkpoints with the same weights and
    different headers (a shipped file written before ``reproducible_train``, a retraining)
    have the same tensors digest."""
    import hashlib

    blob = Path(path).read_bytes()
    n = int.from_bytes(blob[:8], "little")
    header = json.loads(blob[8:8 + n])
    data = memoryview(blob)[8 + n:]
    h = hashlib.sha256()
    for name in sorted(k for k in header if k != "__metadata__"):
        entry = header[name]
        begin, end = entry["data_offsets"]
        h.update(json.dumps([name, entry["dtype"], entry["shape"]]).encode())
        h.update(data[begin:end])
    return h.hexdigest()


def save_checkpoint(module: nn.Module, path: str | os.PathLike, kind: str, fmt: str,
                    config: dict[str, Any], train: dict[str, Any] | None = None,
                    extra: dict[str, str] | None = None) -> None:
    """Write ``module``'s weights with their description, atomically and canonically;
    ``train`` as ``reproducible_train`` leaves it."""
    from safetensors.torch import save

    path = Path(path)
    meta = {"kind": kind, "format": fmt, "config": json.dumps(config, sort_keys=True),
            "train": json.dumps(reproducible_train(train or {}), sort_keys=True,
                                default=str)} | (extra or {})
    tensors = {k: v.detach().contiguous().cpu() for k, v in module.state_dict().items()}
    blob = canonical_header(save(tensors, metadata=meta))
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_bytes(blob)
    os.replace(tmp, path)


def read_metadata(path: str | os.PathLike, kind: str) -> dict[str, str]:
    """The header metadata of a ``kind`` checkpoint, or a one-line ``CheckpointError``."""
    from safetensors import safe_open

    p, what = Path(path), WHAT[kind]
    if p.is_dir():
        raise CheckpointError(f"{what} checkpoint {p} is a directory, not a checkpoint file")
    if not p.is_file():
        raise CheckpointError(f"{what} checkpoint {p} does not exist ({HINTS[kind]})")
    try:
        with safe_open(str(p), framework="pt") as f:
            meta = dict(f.metadata() or {})
    except Exception as exc:  # safetensors raises several types for a bad header
        raise CheckpointError(f"{what} checkpoint {p} is truncated or corrupt, or not a "
                              f"safetensors file ({_first_line(exc)})") from None
    found = meta.get("kind")
    if found != kind:
        was = f"a {found!r} checkpoint" if found else "a safetensors file without a 'kind'"
        raise CheckpointError(f"{what} checkpoint {p} is {was}, not a {KIND_TITLES[kind]} "
                              f"(kind: {found or 'none'}); {HINTS[kind]}")
    return meta


def check_format(meta: dict[str, str], path: str | os.PathLike, kind: str,
                 formats: dict[str, str], unstated: str | None = None) -> str:
    """The architecture name of ``meta``'s format among ``formats`` (format -> name).

    ``unstated``: the format a file without a ``format`` entry is read as (the critic's
    files had one format before the entry existed), else such a file is refused."""
    fmt = meta.get("format", unstated)
    if fmt not in formats:
        names = ", ".join(f"{name} ({f})" for f, name in formats.items())
        raise CheckpointError(f"{WHAT[kind]} checkpoint {path} has format {fmt!r}; this "
                              f"version reads {names}")
    return formats[fmt]


def parse_config(cls: type[C], meta: dict[str, str], path: str | os.PathLike,
                 kind: str) -> C:
    """The architecture dataclass ``cls`` from ``meta['config']``; unknown keys refused."""
    what = WHAT[kind]
    try:
        raw = json.loads(meta["config"])
    except (KeyError, TypeError, ValueError):
        raise CheckpointError(f"{what} checkpoint {path} has no readable config in its "
                              "metadata") from None
    if not isinstance(raw, dict):
        raise CheckpointError(f"{what} checkpoint {path} has a config that is not an object")
    known = {f.name for f in fields(cls)}
    unknown = sorted(set(raw) - known)
    if unknown:
        raise CheckpointError(f"{what} checkpoint {path} has config keys this version does "
                              f"not know: {', '.join(unknown)} (written by a newer version?)")
    from_dict = getattr(cls, "from_dict", None)
    try:
        return from_dict(raw) if from_dict is not None else cls(**raw)
    except (TypeError, ValueError) as exc:
        raise CheckpointError(f"{what} checkpoint {path} has an unusable architecture in its "
                              f"metadata ({_first_line(exc)})") from None


def load_weights(module: nn.Module, path: str | os.PathLike, kind: str, arch: str) -> nn.Module:
    """Load the file's tensors into ``module`` (strict), eval mode; one line on mismatch."""
    from safetensors.torch import load_file

    what = WHAT[kind]
    try:
        state = load_file(str(path))
    except Exception as exc:
        raise CheckpointError(f"{what} checkpoint {path} is truncated or corrupt "
                              f"({_first_line(exc)})") from None
    try:
        module.load_state_dict(state, strict=True)
    except RuntimeError as exc:
        first = str(exc).replace("\n", " ").replace("\t", "")[:160]
        raise CheckpointError(f"{what} checkpoint {path} does not match its architecture: "
                              f"the weights do not match the {arch} architecture its config "
                              f"describes ({first})") from None
    return module.eval()


def load_network(path: str | os.PathLike, kind: str, fmt: str, config_cls: type,
                 net_cls: Callable[[Any], nn.Module], unstated: str | None = None) -> nn.Module:
    """The network a ``kind`` checkpoint of format ``fmt`` describes: its header read and
    checked, ``config_cls`` parsed from it, ``net_cls(config)`` built (a ``ValueError``
    there is an unusable architecture) and the weights loaded (eval mode, CPU); every
    refusal one ``CheckpointError`` line. ``unstated``: the format of a file that names
    none (``check_format``)."""
    meta = read_metadata(path, kind)
    name = getattr(net_cls, "__name__", "network")
    check_format(meta, path, kind, {fmt: name}, unstated=unstated)
    config = parse_config(config_cls, meta, path, kind)
    try:
        net = net_cls(config)
    except ValueError as exc:
        raise CheckpointError(f"{WHAT[kind]} checkpoint {path} has an unusable architecture "
                              f"in its metadata ({exc})") from None
    return load_weights(net, path, kind, name)


def _first_line(exc: BaseException) -> str:
    text = str(exc).strip().splitlines()
    return f"{type(exc).__name__}: {text[0][:120]}" if text else type(exc).__name__
