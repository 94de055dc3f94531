"""What a dataset holds, and what is wrong with it: the numbers behind ``neurhal-loc dataset info``."""

from __future__ import annotations

from collections import Counter
from dataclasses import dataclass, field

import numpy as np

from ..errors import DatasetError
from ..geometry import camera_center
from .dataset import Dataset

# Median depths outside this range usually mean a wrong depth scale (e.g. mm read as m).
PLAUSIBLE_MEDIAN_DEPTH_M = (0.2, 30.0)
HIGH_INVALID_SHARE = 0.5


@dataclass
class DatasetReport:
    root: str
    layout: str
    frames: int
    with_depth: int
    with_pose: int
    image_sizes: dict[str, int]
    depth_sizes: dict[str, int]
    focal_px: tuple[float, float] | None
    camera: str | None = None  # where the colour K came from and how depth is registered to it
    depth_min_m: float | None = None
    depth_median_m: float | None = None
    depth_max_m: float | None = None
    invalid_depth_share: float | None = None
    pose_span_m: list[float] | None = None
    path_length_m: float | None = None
    frames_checked: int = 0
    problems: list[tuple[str, int, list[str]]] = field(default_factory=list)
    warnings: list[str] = field(default_factory=list)


def _size_str(size) -> str:
    return f"{size[0]}x{size[1]}"


def inspect_dataset(dataset: Dataset, max_frames: int | None = None) -> DatasetReport:
    """Decode every frame's colour and depth (or ``max_frames`` evenly spread) and summarise.

    Files that fail to decode join the reader's problems, so the report lists them all.
    """
    frames = dataset.frames
    checked = frames if not max_frames or max_frames >= len(frames) else [
        frames[i] for i in np.linspace(0, len(frames) - 1, max_frames).astype(int)
    ]
    problems = list(dataset.problems)
    depth_sizes: Counter[str] = Counter()
    valid_values: list[np.ndarray] = []
    invalid = total = 0
    all_invalid = []
    for frame in checked:
        try:
            frame.load_color()
            if frame.has_depth:
                depth = frame.load_depth()
                depth_sizes[_size_str(depth.shape[::-1])] += 1
                ok = np.isfinite(depth)
                invalid += int((~ok).sum())
                total += depth.size
                if not ok.any():
                    all_invalid.append(frame.name)
                else:
                    # a subsample per frame keeps the global quantiles cheap on large datasets
                    valid_values.append(depth[ok][:: max(1, int(ok.sum()) // 20000)])
        except DatasetError as err:
            problems.append(err)

    with_pose = [f for f in frames if f.has_pose]
    report = DatasetReport(
        root=str(dataset.root),
        layout=dataset.layout,
        frames=len(frames),
        with_depth=sum(f.has_depth for f in frames),
        with_pose=len(with_pose),
        image_sizes=dict(Counter(_size_str(f.image_size) for f in frames)),
        depth_sizes=dict(depth_sizes),
        focal_px=(float(np.median([f.K[0, 0] for f in frames])), float(np.median([f.K[1, 1] for f in frames]))),
        camera=dataset.camera or None,
        frames_checked=len(checked),
    )
    if valid_values:
        values = np.concatenate(valid_values)
        report.depth_min_m = float(values.min())
        report.depth_median_m = float(np.median(values))
        report.depth_max_m = float(values.max())
    if total:
        report.invalid_depth_share = invalid / total
    if with_pose:
        centres = np.stack([camera_center(f.cam_from_world) for f in with_pose])
        report.pose_span_m = (centres.max(0) - centres.min(0)).tolist()
        report.path_length_m = float(np.linalg.norm(np.diff(centres, axis=0), axis=1).sum())

    report.problems = Dataset(dataset.root, dataset.layout, [], problems).problem_summary()
    report.warnings = _warnings(report, all_invalid)
    return report


def _warnings(report: DatasetReport, all_invalid: list[str]) -> list[str]:
    out = []
    if report.problems:
        n = sum(count for _, count, _ in report.problems)
        out.append(f"{n} file(s) have problems (listed below); those frames are skipped by every stage")
    if all_invalid:
        out.append(f"{len(all_invalid)} frame(s) have no valid depth at all (e.g. {all_invalid[0]}): they cannot be references")
    if report.invalid_depth_share is not None and report.invalid_depth_share > HIGH_INVALID_SHARE:
        out.append(f"{report.invalid_depth_share:.0%} of depth pixels are invalid: few keypoints will have depth")
    lo, hi = PLAUSIBLE_MEDIAN_DEPTH_M
    if report.depth_median_m is not None and not lo <= report.depth_median_m <= hi:
        out.append(
            f"median depth is {report.depth_median_m:.3g} m, outside {lo}-{hi} m: is the depth scale right "
            "(7-Scenes/ScanNet: mm; TUM: 1/5000 m)?"
        )
    if len(report.image_sizes) > 1:
        out.append(f"frames have {len(report.image_sizes)} different image sizes")
    if report.with_pose == 0:
        out.append("no frame has a pose: this can only be a query set")
    elif report.pose_span_m is not None and max(report.pose_span_m) < 1e-6 and report.with_pose > 1:
        out.append("all cameras sit at the same place: are the poses real?")
    return out


HISTOGRAM_EDGES = (0.0, 0.02, 0.1, 0.2, 0.3, 0.4, 0.5, 0.6, 0.7, 0.8, 1.0001)


def overlap_histogram(dataset: Dataset, size: tuple[int, int]) -> list[dict]:
    """Pairs of frames (with depth and pose) per visual-overlap bin, the overlap scored at depth ``size``."""
    from ..covisibility import covisibility_ratios, load_for_covisibility, overlap_cell, overlap_matrix

    frames = [f for f in dataset if f.has_depth and f.has_pose]
    if len(frames) < 2:
        return []
    overlap = overlap_matrix(covisibility_ratios(*load_for_covisibility(frames, size), cell=overlap_cell(size[0])))
    counts, _ = np.histogram(overlap[np.triu_indices(len(frames), 1)], HISTOGRAM_EDGES)
    edges = HISTOGRAM_EDGES
    return [{"from": lo, "to": min(hi, 1.0), "pairs": int(n)} for lo, hi, n in zip(edges[:-1], edges[1:], counts)]
