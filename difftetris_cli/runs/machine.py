"""The machine a run or a timing came from, told apart from its neighbours.

Two VMs that both say "AMD EPYC" in ``/proc/cpuinfo``'s model name can be a Zen 3 without
AVX-512 and a Zen 4 with it; their timings differ by 2x and their bf16 kernels by 10x
(docs/speed.md). So every record that names a CPU also gives its family and model numbers
and the vector extensions that decide which kernels run: AVX2, AVX-512 (F and BF16) and
AMX, as the kernel reports them, and the ISA torch's own kernels chose.
"""

from __future__ import annotations

import platform
from functools import lru_cache
from typing import Any

ISA_FLAGS = ("avx2", "fma", "avx512f", "avx512_bf16", "amx_tile", "amx_bf16")
"""The ``/proc/cpuinfo`` flags a record lists (present ones, in this order)."""


def _cpuinfo(text: str) -> dict[str, str]:
    """The first processor's ``key: value`` lines of ``/proc/cpuinfo``'s text."""
    out: dict[str, str] = {}
    for line in text.splitlines():
        if not line.strip():
            if out:
                break
            continue
        key, _, value = line.partition(":")
        out.setdefault(key.strip(), value.strip())
    return out


def cpu_info(text: str | None = None) -> dict[str, Any]:
    """``{"cpu", "vendor", "family", "model", "isa"}`` of this machine (``text``: a
    ``/proc/cpuinfo`` to read instead). ``cpu`` is the model name (else ``platform``'s
    word), ``family`` and ``model`` ints (None where unknown), ``isa`` the ``ISA_FLAGS``
    present."""
    if text is None:
        text = _proc_cpuinfo()
    info = _cpuinfo(text)
    flags = set(info.get("flags", "").split())

    def number(key: str) -> int | None:
        try:
            return int(info[key])
        except (KeyError, ValueError):
            return None

    return {"cpu": info.get("model name") or platform.processor() or platform.machine()
            or "unknown",
            "vendor": info.get("vendor_id"), "family": number("cpu family"),
            "model": number("model"), "isa": [f for f in ISA_FLAGS if f in flags]}


@lru_cache(maxsize=1)
def _proc_cpuinfo() -> str:
    try:
        with open("/proc/cpuinfo", encoding="utf-8") as f:
            return f.read()
    except OSError:
        return ""


def cpu_label(info: dict[str, Any] | None = None) -> str:
    """One line that tells CPUs apart, e.g. ``AMD EPYC (family 25 model 1; avx2 fma; no
    AVX-512, no AMX)``."""
    info = cpu_info() if info is None else info
    parts = []
    if info["family"] is not None:
        parts.append(f"family {info['family']} model {info['model']}")
    isa = info["isa"]
    parts.append(" ".join(isa) if isa else "no AVX2")
    missing = [name for name, flag in (("AVX-512", "avx512f"), ("AMX", "amx_tile"))
               if flag not in isa]
    if missing:
        parts.append(", ".join(f"no {m}" for m in missing))
    return f"{info['cpu']} ({'; '.join(parts)})"
