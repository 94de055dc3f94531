"""The localize stage: a pose per query from its pairs' correspondence maps (NRE or LO-RANSAC on
the maps' argmax) or the identity baseline; results in COLMAP/hloc format plus one JSON record per
query. Resumable; a query whose data is bad is recorded as failed with its reason. Queries run on an
executor (execution.py); this process is the results files' only writer."""

from __future__ import annotations

import logging
import time
from collections import OrderedDict
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Callable

import numpy as np

from .data.dataset import Dataset
from .errors import DatasetError
from .execution import ExecutorOptions, execute
from .geometry import invert_pose, lift, transform_points
from .pose.nre import NREEstimator, build_correspondences
from .pose.ransac import DEFAULT_MAX_ERROR_PX, DEFAULT_MIN_INLIERS, estimate_pose
from .stores.maps import MapsReader, PairMaps
from .stores.results import ResultsWriter, pose_vector

logger = logging.getLogger(__name__)

ESTIMATORS = ("nre", "lo-ransac", "identity")
# NRE: a pose needs this many supporting keypoints (pose/nre.py SUPPORT_NATS), and this share of all
# keypoints. With the shipped weights, 0.3 kept every right pose of 76 on the real HoloLens frames
# (failing 35 of 74 wrong ones) and 9 of 10 on the demo's synthetic scene (failing 10 of 20 wrong);
# 0.4 failed more wrong poses but also 2 and 4 right ones. It belongs to the weights: recalibrate
# when they change (every record keeps support_fraction, and a rejected pose, for that).
DEFAULT_MIN_SUPPORT = 12
DEFAULT_MIN_SUPPORT_FRACTION = 0.3
ARGMAX_THRESHOLD_CELLS = 1.5  # LO-RANSAC on NeurHal's argmax: threshold in map cells
# LO-RANSAC on NeurHal's argmax (every keypoint gives a correspondence, most of them wrong when the
# maps are diffuse): a pose needs this share of inliers. With the shipped weights 0.2 kept all 79
# right poses of 150 HoloLens queries and failed 37 of the 71 wrong ones; on the demo scene it kept
# 14 of 15 right and failed 10 of 15 wrong. Local-feature matches have no such default: their
# matcher already drops unmatched keypoints.
DEFAULT_ARGMAX_MIN_INLIER_RATIO = 0.2
# The thresholds above belong to the weights: a checkpoint may carry its own calibrated values (its
# "localize_defaults": min_support_fraction, argmax_min_inlier_ratio); match copies them into maps.h5,
# and localize uses them unless the user gives a value (with_calibrated_thresholds).


@dataclass
class LocalizeOptions:
    estimator: str = "nre"
    p3p_iterations: int = 5000
    top_fraction: float = 0.2
    min_support: int = DEFAULT_MIN_SUPPORT
    min_support_fraction: float | None = None  # default: the weights' calibrated value, else DEFAULT_MIN_SUPPORT_FRACTION
    ransac_max_error_px: float | None = None  # default: 12 px on local features, 1.5 map cells on NeurHal argmax
    ransac_min_inliers: int = DEFAULT_MIN_INLIERS
    ransac_min_inlier_ratio: float | None = None  # default: 0.2 on NeurHal argmax, none on local-feature matches
    seed: int = 0
    # NRE: also refine from the LO-RANSAC pose on the maps' argmax and keep the lower NRE. Off by
    # default: with the shipped weights it changed recall by +1 query of 150 (HoloLens) and -1 of 30
    # (demo scene), and took 1.9x the time on the demo scene.
    ransac_start: bool = False
    matches: Path | None = None  # local-feature matches.h5 instead of maps, for lo-ransac
    features: Path | None = None


@dataclass
class LocalizeSummary:
    localized: int = 0
    failed: dict[str, str] = field(default_factory=dict)
    skipped: int = 0
    seconds: float = 0.0


def group_by_query(pairs: list[tuple[str, str]]) -> "OrderedDict[str, list[str]]":
    groups: OrderedDict[str, list[str]] = OrderedDict()
    for q, r in pairs:
        groups.setdefault(q, [])
        if r not in groups[q]:
            groups[q].append(r)
    return groups


def argmax_correspondences(pair_maps: list[PairMaps], references: list) -> tuple[np.ndarray, np.ndarray]:
    """NeurHal + LO-RANSAC: each keypoint's map argmax, back in query pixels, with its 3D point."""
    pts2d, pts3d = [], []
    for pm, ref in zip(pair_maps, references):
        W = pm.plane_size[0]
        best = np.array([idx[0] if len(idx) else -1 for idx in pm.cells_index])
        has = best >= 0
        cells = np.stack([best % W, best // W], 1).astype(np.float64)
        K_C_inv = np.linalg.inv(pm.K_C)
        pix = cells @ K_C_inv[:2, :2].T + K_C_inv[:2, 2]
        X = transform_points(invert_pose(ref.cam_from_world), lift(pm.keypoints.astype(np.float64), pm.depth, ref.K))
        pts2d.append(pix[has])
        pts3d.append(X[has])
    return np.concatenate(pts2d), np.concatenate(pts3d)


def localize_queries(
    references: Dataset,
    queries: Dataset,
    pairs: list[tuple[str, str]],
    output: str | Path,
    maps: str | Path | None,
    options: LocalizeOptions | None = None,
    progress: Callable[[int, int], None] | None = None,
    executor: ExecutorOptions | None = None,
) -> LocalizeSummary:
    options = options or LocalizeOptions()
    if options.estimator not in ESTIMATORS:
        raise ValueError(f"unknown estimator {options.estimator!r}; known: {', '.join(ESTIMATORS)}")
    if options.matches is not None:
        if options.estimator != "lo-ransac":
            raise DatasetError(options.matches, "local-feature matches work with --estimator lo-ransac only")
        if maps is not None:
            raise DatasetError(options.matches, "give --maps or --matches, not both")
    elif options.estimator != "identity" and maps is None:
        raise DatasetError(None, f"estimator {options.estimator} needs --maps (or --matches for lo-ransac)")
    if maps is not None:
        with MapsReader(maps) as reader:  # a missing or foreign store is one clear error before any work
            options = with_calibrated_thresholds(options, reader.attrs.get("localize_defaults") or {})
    groups = group_by_query(pairs)
    writer = ResultsWriter(output)
    other = {rec.get("estimator") for rec in writer.done.values()} - {options.estimator}
    if other:
        raise DatasetError(output, f"holds results of estimator {sorted(other)[0]}; resuming it with {options.estimator} "
                           "would mix them: use another --output")
    summary = LocalizeSummary(skipped=sum(q in writer.done for q in groups))
    todo = [(q, tuple(refs)) for q, refs in groups.items() if q not in writer.done]
    worker = QueryLocalizer(references, queries, maps, options)
    started = time.perf_counter()
    finished = summary.skipped
    if progress:
        progress(finished, len(groups))
    for outcome in execute(worker.factory, todo, executor):
        q, refs = outcome.item
        record = {"query": q, "references": list(refs), "estimator": options.estimator}
        if outcome.ok:
            pose, details = outcome.value
        else:
            pose, details = None, {"status": "failed", "reason": outcome.error}
        record.update(details)
        if outcome.attempts > 1:
            record["attempts"] = outcome.attempts
        writer.add(record, pose)
        if pose is None:
            summary.failed[q] = record.get("reason", "failed")
        else:
            summary.localized += 1
        finished += 1
        if progress:
            progress(finished, len(groups))
    summary.seconds = time.perf_counter() - started
    return summary


def with_calibrated_thresholds(options: LocalizeOptions, calibrated: dict) -> LocalizeOptions:
    """``options`` with every threshold left unset taken from the weights' calibration, else the module default."""
    support = options.min_support_fraction
    if support is None:
        support = float(calibrated.get("min_support_fraction", DEFAULT_MIN_SUPPORT_FRACTION))
    ratio = options.ransac_min_inlier_ratio
    if ratio is None and options.matches is None:  # local-feature matches have no inlier-share default
        ratio = float(calibrated.get("argmax_min_inlier_ratio", DEFAULT_ARGMAX_MIN_INLIER_RATIO))
    return replace(options, min_support_fraction=support, ransac_min_inlier_ratio=ratio)


class QueryLocalizer:
    """Estimates one query's pose from its references; picklable, opening its stores once per worker
    (read-only, so any number of workers read the same maps.h5)."""

    def __init__(self, references: Dataset, queries: Dataset, maps: str | Path | None, options: LocalizeOptions):
        self.references, self.queries, self.maps, self.options = references, queries, maps, options
        self.reader = None
        self.estimator = NREEstimator(options.p3p_iterations, options.top_fraction, seed=options.seed)

    def factory(self) -> "QueryLocalizer":
        return self

    def __getstate__(self) -> dict:
        return {**self.__dict__, "reader": None}

    def __call__(self, item: tuple[str, tuple[str, ...]]) -> tuple[np.ndarray | None, dict]:
        if self.reader is None and self.maps is not None:
            self.reader = MapsReader(self.maps)
        q, refs = item
        t0 = time.perf_counter()
        try:
            pose, details = _localize_one(q, list(refs), self.references, self.queries, self.reader, self.estimator, self.options)
        except DatasetError as err:
            pose, details = None, {"status": "failed", "reason": str(err)}
        details["seconds"] = round(time.perf_counter() - t0, 4)
        return pose, details


def _localize_one(q, refs, references: Dataset, queries: Dataset, reader, estimator: NREEstimator, options):
    if q not in queries:
        raise DatasetError(queries.root, f"query {q} is not in the dataset")
    missing = [r for r in refs if r not in references]
    if missing:
        raise DatasetError(references.root, f"reference {missing[0]} is not in the dataset")
    ref_frames = [references[r] for r in refs]
    if options.estimator == "identity":
        return ref_frames[0].cam_from_world.copy(), {"status": "ok"}
    query = queries[q]
    if options.matches is not None:
        return _localize_from_matches(q, query, refs, ref_frames, options)
    available = [(r, f) for r, f in zip(refs, ref_frames) if (q, r) in reader]
    if not available:
        raise DatasetError(reader.path, f"has no maps for query {q} (run match first)")
    pair_maps = reader.read_batch([(q, r) for r, _ in available])
    frames = [f for _, f in available]
    details = {"references_used": [r for r, _ in available]}
    if options.estimator == "nre":
        corr = build_correspondences(pair_maps, frames, query.K)
        extra = []
        if options.ransac_start:
            start, _ = _argmax_ransac(pair_maps, frames, query, options)
            extra = [start.cam_from_world] if start.cam_from_world is not None else []
        result = estimator.estimate(corr, extra_starts=extra)
        details.update(cost=result.cost, support=result.support, keypoints=result.keypoints, start=result.start,
                       support_fraction=round(result.support / max(result.keypoints, 1), 4),
                       timings={k: round(v, 4) for k, v in result.timings.items()})
        if result.cam_from_world is None:
            return None, {**details, "status": "failed", "reason": result.status}
        needed = max(options.min_support, int(np.ceil(options.min_support_fraction * result.keypoints)))
        if result.support < needed:
            return _rejected(details, f"low support ({result.support} < {needed} keypoints)", result.cam_from_world)
        return result.cam_from_world, {**details, "status": "ok"}
    result, threshold = _argmax_ransac(pair_maps, frames, query, options)
    details.update(threshold_px=round(threshold, 3), timings={"total_s": round(result.seconds, 4)})
    return _ransac_outcome(result, details, options.ransac_min_inlier_ratio)  # resolved by with_calibrated_thresholds


def _argmax_ransac(pair_maps: list[PairMaps], frames: list, query, options: LocalizeOptions):
    """NeurHal + LO-RANSAC: pycolmap on the maps' argmax; (result, threshold in query pixels)."""
    pts2d, pts3d = argmax_correspondences(pair_maps, frames)
    # an argmax is only known to a map cell: the threshold is in cells unless one is given
    cell_px = 1.0 / pair_maps[0].K_C[0, 0]
    threshold = options.ransac_max_error_px or ARGMAX_THRESHOLD_CELLS * cell_px
    return estimate_pose(pts2d, pts3d, query.K, query.image_size, threshold, options.ransac_min_inliers, options.seed), threshold


def sample_depth(depth: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Depth at sub-pixel points: bilinear where the four neighbours are valid, else the nearest valid
    of them, else NaN."""
    h, w = depth.shape
    x = np.clip(points[:, 0], 0, w - 1)
    y = np.clip(points[:, 1], 0, h - 1)
    x0 = np.minimum(np.floor(x).astype(np.intp), w - 2)
    y0 = np.minimum(np.floor(y).astype(np.intp), h - 2)
    fx, fy = x - x0, y - y0
    corners = [(y0, x0, (1 - fx) * (1 - fy)), (y0, x0 + 1, fx * (1 - fy)), (y0 + 1, x0, (1 - fx) * fy), (y0 + 1, x0 + 1, fx * fy)]
    vals = np.stack([depth[yy, xx] for yy, xx, _ in corners], 1)
    weights = np.stack([wt for _, _, wt in corners], 1)
    out = (vals * weights).sum(1)
    partial = ~np.all(np.isfinite(vals), 1)
    masked = np.where(np.isfinite(vals), weights, -1.0)
    nearest = vals[np.arange(len(vals)), masked.argmax(1)]
    out[partial] = np.where(np.isfinite(vals[partial]).any(1), nearest[partial], np.nan)
    return out


def _localize_from_matches(q, query, refs, ref_frames, options):
    from .match import features_path_for
    from .pose.ransac import estimate_pose
    from .stores.matches import read_matches

    features = options.features or features_path_for(options.matches)
    pts2d, pts3d, used = [], [], []
    for r, ref in zip(refs, ref_frames):
        try:
            kq, kr, _ = read_matches(options.matches, features, q, r)
        except DatasetError as err:
            logger.debug("%s", err)
            continue
        depth = ref.load_depth()
        d = sample_depth(depth, kr)
        X = transform_points(invert_pose(ref.cam_from_world), lift(kr.astype(np.float64), d, ref.K))
        pts2d.append(kq.astype(np.float64))
        pts3d.append(X)
        used.append(r)
    if not used:
        raise DatasetError(options.matches, f"has no matches for query {q}")
    result = estimate_pose(np.concatenate(pts2d), np.concatenate(pts3d), query.K, query.image_size,
                           options.ransac_max_error_px or DEFAULT_MAX_ERROR_PX, options.ransac_min_inliers, options.seed)
    details = {"references_used": used, "timings": {"total_s": round(result.seconds, 4)}}
    return _ransac_outcome(result, details, options.ransac_min_inlier_ratio or 0.0)


def _ransac_outcome(result, details: dict, min_inlier_ratio: float) -> tuple[np.ndarray | None, dict]:
    """The pose and record of a LO-RANSAC run; too small a share of inliers is a failure, its pose kept
    in the record."""
    ratio = result.inliers / max(result.correspondences, 1)
    details = {**details, "inliers": result.inliers, "correspondences": result.correspondences,
               "inlier_ratio": round(ratio, 4)}
    if result.cam_from_world is None:
        return None, {**details, "status": "failed", "reason": result.status}
    if ratio < min_inlier_ratio:
        return _rejected(details, f"low inlier share ({ratio:.3f} < {min_inlier_ratio:g})", result.cam_from_world)
    return result.cam_from_world, {**details, "status": "ok"}


def _rejected(details: dict, reason: str, cam_from_world: np.ndarray) -> tuple[None, dict]:
    """A pose too weakly supported: a failure whose record keeps the pose, so that a looser threshold
    needs no rerun."""
    return None, {**details, "status": "failed", "reason": reason,
                  "rejected_pose": [round(v, 8) for v in pose_vector(cam_from_world)]}
