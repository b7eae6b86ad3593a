"""Training precision: whether bf16 autocast runs natively here, and what "auto" means.

Shared by the trainers (SV-Net behavioural cloning and DAgger, the segmenter); the stages
resolve the configured value once and record what it resolved to.
"""

from __future__ import annotations

import torch

PRECISIONS = ("auto", "fp32", "bf16")


def _cpu_has_bf16_instructions() -> bool:
    """AVX-512 BF16 or AMX-BF16 in /proc/cpuinfo (Linux x86). oneDNN's own check also says yes
    on plain AVX-512, where bf16 is emulated and slower than fp32, so "auto" asks this too.
    Where /proc/cpuinfo does not exist (macOS, Windows) it trusts oneDNN."""
    try:
        with open("/proc/cpuinfo", encoding="ascii", errors="replace") as f:
            for line in f:
                if line.startswith("flags"):
                    flags = set(line.split(":", 1)[1].split())
                    return bool(flags & {"avx512_bf16", "amx_bf16"})
    except OSError:
        return True
    return True  # no flags line (not x86): trust oneDNN


def bf16_supported(device: str | torch.device = "cpu") -> bool:
    """Whether bf16 autocast runs natively on `device` (CPU: oneDNN's bf16 path with AVX-512
    BF16 or AMX instructions; CUDA: the GPU's bf16 support)."""
    device = torch.device(device)
    if device.type == "cuda":
        return bool(torch.cuda.is_available() and torch.cuda.is_bf16_supported())
    if device.type != "cpu":
        return False
    try:
        onednn = bool(torch.ops.mkldnn._is_mkldnn_bf16_supported())
    except (AttributeError, RuntimeError):  # a torch built without oneDNN
        return False
    return onednn and _cpu_has_bf16_instructions()


def resolve_precision(precision: str, device: str | torch.device = "cpu") -> str:
    """"fp32" or "bf16" for a requested precision (one of PRECISIONS) on `device`."""
    if precision not in PRECISIONS:
        raise ValueError(f"precision must be one of {PRECISIONS}, got {precision!r}")
    if precision == "fp32":
        return "fp32"
    supported = bf16_supported(device)
    if precision == "bf16" and not supported:
        raise ValueError(f"precision bf16: this {torch.device(device).type} has no bf16 support "
                         "(use precision=auto or fp32)")
    return "bf16" if supported else "fp32"
