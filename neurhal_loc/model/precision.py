"""Numeric precision of the network: float32, or bfloat16 autocast where the hardware runs it natively.

bfloat16 makes the forward pass 1.4x faster on a CPU with AMX (640x480, benchmarks/bench_network.py;
recent GPUs run it natively too) but is emulated, and about 20x slower, on CPUs without it: so "auto" asks the hardware, never guesses.
The correspondence maps' last product and log-softmax stay float32 either way (see NeurHal.forward).
"""

from __future__ import annotations

import contextlib
import functools
from pathlib import Path
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    import torch

# torch is imported inside the functions: the CLI imports PRECISIONS for its options, and starts fast.
PRECISIONS = ("auto", "fp32", "bf16")


def device_problem(name: str) -> str | None:
    """What keeps ``name`` ("cpu", "cuda", "cuda:N") from being a device of this machine, as "NAME is not ..." or
    "NAME: ...", or None. The one check of --device and of a training config's device."""
    import torch

    try:
        device = torch.device(name)
    except RuntimeError:
        return f"{name!r} is not a device (cpu, cuda or cuda:N)"
    if device.type not in ("cpu", "cuda"):
        return f"{name!r}: only cpu and cuda devices are supported"
    if device.type == "cpu" and device.index not in (None, 0):  # torch has one CPU device; cpu:3 fails deep in loading
        return f"{name!r}: there is one CPU device, 'cpu' (torch spreads its threads over the cores)"
    if device.type == "cuda" and not torch.cuda.is_available():
        return f"{name!r}: this machine has no CUDA device; use cpu"
    if device.type == "cuda" and device.index is not None and device.index >= torch.cuda.device_count():
        return f"{name!r}: this machine has {torch.cuda.device_count()} CUDA device(s)"
    return None
BF16_CPU_FLAGS = ("amx_bf16", "avx512_bf16")  # /proc/cpuinfo flags of native bfloat16 arithmetic


@functools.lru_cache(maxsize=1)
def cpu_has_native_bf16(cpuinfo: str = "/proc/cpuinfo") -> bool:
    """True where /proc/cpuinfo lists AMX-BF16 or AVX512-BF16; False where it cannot be read (not Linux)."""
    try:
        text = Path(cpuinfo).read_text()
    except OSError:
        return False
    flags = set()
    for line in text.splitlines():
        if line.startswith("flags"):
            flags.update(line.split(":", 1)[-1].split())
    return any(flag in flags for flag in BF16_CPU_FLAGS)


def resolve_precision(requested: str, device: "str | torch.device") -> str:
    """'auto' -> 'bf16' where ``device`` runs bfloat16 natively, else 'fp32'; 'fp32'/'bf16' are kept."""
    if requested not in PRECISIONS:
        raise ValueError(f"precision {requested!r} is not one of {', '.join(PRECISIONS)}")
    if requested != "auto":
        return requested
    import torch

    device = torch.device(device)
    if device.type == "cuda":
        return "bf16" if torch.cuda.is_bf16_supported() else "fp32"
    return "bf16" if device.type == "cpu" and cpu_has_native_bf16() else "fp32"


def autocast(precision: str, device: "str | torch.device") -> contextlib.AbstractContextManager:
    """The autocast context of a resolved precision ('fp32' or 'bf16') on ``device``."""
    import torch

    device_type = torch.device(device).type
    return torch.autocast(device_type, dtype=torch.bfloat16, enabled=precision == "bf16")
