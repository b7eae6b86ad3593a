"""What the machine is, for run records and benchmark results: numbers and bits measured on one
CPU kind need not carry over to another (bf16 training needs AVX-512 BF16 or AMX; compiled
kernels vectorize for what the CPU has), so every record names the CPU it came from."""

from __future__ import annotations

import os
import platform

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
