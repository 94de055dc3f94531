"""Resource checks made before a batch starts: a network size whose maps cannot fit in this machine's
memory is refused with one line, instead of each pair asking for tens of GB, being retried and ending in
the kernel's out-of-memory killer (issue 32: ``--resize 4000x2664``)."""

from __future__ import annotations

from pathlib import Path

from .errors import UsageError

# Peak memory of one pair over its dense (keypoints x query cells) float32 score matrix, measured with the
# shipped network on TUM frames (ru_maxrss, float32, CPU): 11.3x at 320x240, 5.1x at 640x480, 4.1x at
# 1280x960 (4.6 GB for 14,670 keypoints x 19,200 cells). The matrix dominates from 640x480 on.
PEAK_OVER_DENSE_MAPS = 4.0
MEMINFO = Path("/proc/meminfo")


def pair_memory_bytes(keypoints: int, query_cells: int) -> int:
    """Peak memory one NeurHal pair needs: PEAK_OVER_DENSE_MAPS times its dense float32 map matrix."""
    return int(PEAK_OVER_DENSE_MAPS * keypoints * query_cells * 4)


def available_memory_bytes(device: str) -> int | None:
    """Memory this process can still take on ``device``: free GPU memory on CUDA, MemAvailable on a Linux CPU;
    None where it cannot be told (the check is then skipped)."""
    if device.startswith("cuda"):
        import torch

        return int(torch.cuda.mem_get_info(torch.device(device))[0])
    try:
        for line in MEMINFO.read_text().splitlines():
            if line.startswith("MemAvailable:"):
                return int(line.split()[1]) * 1024
    except (OSError, ValueError, IndexError):
        pass
    return None


def check_pair_memory(keypoints: int, query_cells: int, workers: int, device: str, size_text: str) -> None:
    """A usage error when ``workers`` pairs at once (one per worker on this machine) need more memory than
    ``device`` has available; ``size_text`` names the setting that decides it."""
    needed = pair_memory_bytes(keypoints, query_cells) * workers
    available = available_memory_bytes(device)
    if available is None or needed <= available:
        return
    each = f" ({workers} workers at once)" if workers > 1 else ""
    raise UsageError(f"network size {size_text} needs about {needed / 2**30:.1f} GiB for its maps{each} "
                     f"({keypoints:,} keypoints x {query_cells:,} query cells), and {device} has "
                     f"{available / 2**30:.1f} GiB available: use a smaller --resize or a larger --grid-cell")
