"""The architecture seam: one record per plan-model architecture, registered in one table.

Everything that differs between plan models is a field of its ``Architecture`` record: the
checkpoint format that names it, how a checkpoint loads and saves, the planner options it
uses (a dataclass with defaults and ``validate``), the reranks it supports, how its planner
is built and how it trains. ``eval``, ``bench``, ``train-denoiser``, ``report`` and the
figures ask this table (``architecture``, ``of_checkpoint``, ``check_options``); none of
them tells architectures apart by a name, a label or a class.

``maskgit`` is the paper's MaskGIT plan denoiser (the shipped checkpoint ``v1``); ``causal``
is the piece-aware causal plan model with a key/value cache (the shipped ``v2``).
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, fields
from typing import Any

from ..errors import OptionError, check_choice
from .base import Architecture
from .causal.arch import CAUSAL, CausalOptions
from .checkpoints import check_format, read_metadata
from .maskgit.arch import MASKGIT, MaskGITOptions

ARCHITECTURES: dict[str, Architecture] = {a.name: a for a in (MASKGIT, CAUSAL)}
"""Every architecture, by name: the one table."""


@dataclass
class ArchitectureOptions(MaskGITOptions, CausalOptions):
    """The options of every architecture, side by side: the flat fields of ``eval``'s and
    ``bench``'s configs (each architecture reads its own, ``check_options`` refuses the
    others when they are set)."""


OPTION_OWNERS: dict[str, tuple[str, ...]] = {}
"""Option name -> the architectures that use it."""
for _arch in ARCHITECTURES.values():
    for _f in fields(_arch.options):
        OPTION_OWNERS.setdefault(_f.name, ())
        OPTION_OWNERS[_f.name] += (_arch.name,)
ALL_RERANKS: tuple[str, ...] = tuple(dict.fromkeys(r for a in ARCHITECTURES.values()
                                                   for r in a.reranks))
"""Every ``--rerank`` some architecture implements (each planner checks its own)."""
SHIPPED_ARCH: dict[str, str] = {a.shipped: a.name for a in ARCHITECTURES.values()}
"""Shipped checkpoint name -> its architecture."""


ARCH_NAMES: tuple[str, ...] = (*ARCHITECTURES, *SHIPPED_ARCH)
"""What ``--arch`` takes: an architecture's name, or the shipped checkpoint name that
stands for it (``v1``, ``v2``)."""


def architecture(name: str) -> Architecture:
    """The record of ``name`` (an architecture, or a shipped checkpoint's name for its
    architecture); an ``OptionError`` naming the choices otherwise."""
    check_choice("arch", name, ARCH_NAMES)
    return ARCHITECTURES[SHIPPED_ARCH.get(name, name)]


def of_checkpoint(meta: Mapping[str, str], path: str) -> Architecture:
    """The architecture a denoiser checkpoint's ``format`` names (one line otherwise)."""
    formats = {a.checkpoint_format: a.name for a in ARCHITECTURES.values()}
    return ARCHITECTURES[check_format(dict(meta), path, "denoiser", formats)]


def of_file(path: str) -> Architecture:
    """The architecture of the denoiser checkpoint at ``path`` (its header only)."""
    return of_checkpoint(read_metadata(path, "denoiser"), path)


def options_for(arch: Architecture, values: Any) -> Any:
    """``arch``'s options dataclass filled from the same-named attributes of ``values``
    (a config with the flat fields), validated."""
    opts = arch.options(**{f.name: getattr(values, f.name) for f in fields(arch.options)})
    opts.validate()
    return opts


def check_options(arch: Architecture, values: Any, denoiser: str | None = None) -> None:
    """Refuse, with one ``OptionError``, an option ``arch`` does not use that ``values``
    sets away from its default (it would be recorded and silently ignored), and a rerank
    ``arch`` does not implement. ``denoiser`` names the checkpoint in the message."""
    which = f"the {denoiser or arch.shipped} denoiser ({arch.name})"
    own = {f.name for f in fields(arch.options)}
    for name, owners in OPTION_OWNERS.items():
        if name in own:
            continue
        default = next(f.default for f in fields(ArchitectureOptions) if f.name == name)
        value = getattr(values, name)
        if value != default:
            shown = "" if isinstance(value, bool) else f"{value} "
            raise OptionError(name, f"{shown}on {which}: not supported (only "
                                    f"{', '.join(owners)} uses it)")
    rerank = getattr(values, "rerank", None)
    if rerank is not None and rerank not in arch.reranks:
        raise OptionError("rerank", f"{rerank} on {which}: not supported (it ranks by "
                                    f"{', '.join(arch.reranks)})")


def stored_arch(config: Mapping[str, Any]) -> str | None:
    """The architecture of a stored eval config: its ``arch`` entry, or, for a config
    written before the entry existed, what it was: the architecture of the shipped
    checkpoint with its recorded sha256, else of its recorded shipped name, else the
    paper's (the only one before any other existed). None when no plan model played."""
    if config.get("arch"):
        return str(config["arch"])
    if config.get("planner", "diffusion") != "diffusion" or not (
            config.get("denoiser") or config.get("denoiser_sha256")):
        return None
    from .. import weights

    digest = config.get("denoiser_sha256")
    for path in weights.DENOISERS.values():
        if digest and path.is_file() and weights.sha256(path) == digest:
            return of_file(str(path)).name
    shipped = weights.DENOISERS.get(str(config.get("denoiser")))
    if shipped is not None and shipped.is_file():
        return of_file(str(shipped)).name
    return MASKGIT.name


__all__ = ["ALL_RERANKS", "ARCHITECTURES", "ARCH_NAMES", "Architecture", "ArchitectureOptions",
           "architecture", "check_options", "of_checkpoint", "of_file", "options_for",
           "stored_arch"]
