"""Settings a machine decides, resolved before stage keys are built (pipeline.yaml's `resolve:`).

A stage's key must name the computation a machine will actually do: with a shared cache, a
bf16 machine must never serve its weights to an fp32 one under the key of "precision: auto".
So "auto" is resolved here, from the CPU's flags, before the key is built, and the stage gets
the resolved value. Torch-free: this runs on every command, `singer status` included.
"""

from __future__ import annotations

PRECISIONS = ("auto", "fp32", "bf16")


def cpu_has_bf16() -> bool:
    """AVX-512 BF16 or AMX-BF16 among the CPU's flags (Linux /proc/cpuinfo). Elsewhere, or
    without a flags line, False: "auto" means bf16 only where the CPU is known to run it
    natively (oneDNN also says yes on plain AVX-512, where bf16 is emulated and slower)."""
    try:
        with open("/proc/cpuinfo", encoding="ascii", errors="replace") as f:
            for line in f:
                if line.startswith("flags"):
                    return bool(set(line.split(":", 1)[1].split()) & {"avx512_bf16", "amx_bf16"})
    except OSError:
        return False
    return False


def precision(value) -> str:
    """"fp32" or "bf16" for a configured training precision (one of PRECISIONS). An explicit
    "bf16" stays bf16; the stage fails clearly where this machine cannot run it."""
    if value not in PRECISIONS:
        raise ValueError(f"expected one of {', '.join(PRECISIONS)}")
    if value == "auto":
        return "bf16" if cpu_has_bf16() else "fp32"
    return str(value)
