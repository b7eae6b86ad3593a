"""What the machine is, for run records and benchmark results: numbers and bits measured on one
CPU kind need not carry over to another (bf16 training needs AVX-512 BF16 or AMX; compiled
kernels vectorize for what the CPU has), so every record names the CPU it came from."""

from __future__ import annotations

import os
import platform
import re

# x86 extensions that change what this project computes or how fast.
_X86_FLAGS = ("avx2", "fma", "avx512f", "avx512_bf16", "amx_bf16", "amx_tile")
# Arm's counterparts (the `Features` line): NEON, SVE, bf16 instructions.
_ARM_FEATURES = ("asimd", "sve", "sve2", "bf16")


def cpu_description(cpuinfo: str | None = None) -> dict:
    """{"model", "flags"}: the CPU's model name and which of the extensions above it has, from
    /proc/cpuinfo (`cpuinfo` gives its text instead). `flags` is None where the text lists
    none (not Linux, or a kernel that does not say), so "none of these" and "unknown" differ;
    the model falls back to the machine type (x86_64, arm64)."""
    if cpuinfo is None:
        try:
            with open("/proc/cpuinfo", encoding="ascii", errors="replace") as f:
                cpuinfo = f.read()
        except OSError:
            cpuinfo = ""
    model, listed, known = "", None, _X86_FLAGS
    for line in cpuinfo.splitlines():
        name, _, value = line.partition(":")
        name = name.strip()
        if name == "model name" and not model:
            model = value.strip()
        elif name in ("flags", "Features") and listed is None:
            listed = set(value.split())
            known = _X86_FLAGS if name == "flags" else _ARM_FEATURES
    return {"model": model or platform.machine() or "unknown",
            "flags": None if listed is None else [flag for flag in known if flag in listed]}


def available_cores() -> int:
    """The CPUs this process may run on (its affinity mask where the OS has one, which a
    container or `taskset` narrows), else the machine's count."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except (AttributeError, OSError):
        return max(1, os.cpu_count() or 1)


_BF16 = ("amx_bf16", "avx512_bf16")


def _family(model: str) -> str:
    """Vendor and brand ("AMD EPYC", "Intel Xeon"), else the cleaned model name: model numbers
    of one family differ between hosts of the same cloud type, while the flags carry what
    changes this project's numbers and bits."""
    text = re.sub(r"\((?:R|TM)\)", " ", model, flags=re.IGNORECASE)
    text = re.sub(r"@.*$", " ", text)  # the clock speed
    words = [w for w in text.split() if w.upper() != "CPU" and w.lower() != "processor"
             and not re.fullmatch(r"\d+-core", w, flags=re.IGNORECASE)]
    for index, word in enumerate(words):
        if word.lower() in ("amd", "intel") and index + 1 < len(words):
            return f"{'AMD' if word.lower() == 'amd' else 'Intel'} {words[index + 1]}"
    return " ".join(words) or "unknown CPU"


def _tier(flags: list[str] | None) -> list[str]:
    """The extensions that set a kind apart: bf16 support if any, else the widest vectors."""
    if flags is None:
        return ["flags unknown"]
    if any(f in flags for f in ("asimd", "sve", "sve2", "bf16")):  # Arm's Features line
        vector = next((f for f in ("sve2", "sve", "asimd") if f in flags), None)
        return [f for f in (vector, "bf16" if "bf16" in flags else None) if f]
    bf16 = [f for f in _BF16 if f in flags]
    if bf16:
        return bf16
    for flag in ("avx512f", "avx2"):
        if flag in flags:
            return [flag]
    return ["no avx2"]


def cpu_kind(cpu: dict | None) -> str:
    """A stable label for `singer.pipeline.host.cpu_description()`'s {"model", "flags"}:
    "AMD EPYC (avx2)", "Intel Xeon (amx-bf16, avx512-bf16)"."""
    if not cpu:
        return "unknown CPU"
    tier = ", ".join(f.replace("_", "-") for f in _tier(cpu.get("flags")))
    return f"{_family(str(cpu.get('model') or ''))} ({tier})"
