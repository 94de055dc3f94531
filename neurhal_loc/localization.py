"""The localize stage: a pose per query from its pairs' correspondence maps (NRE or LO-RANSAC on
the maps' argmax), from local-feature matches (LO-RANSAC), from both (NRE over maps and matches, or
``auto``: the matches' LO-RANSAC pose when it is confident, else NRE over both), or the identity
baseline; results in COLMAP/hloc format plus one JSON record per query. Resumable; a query whose data
is bad is recorded as failed with its reason, or given its best reference's pose marked ``prior`` with
``fallback="reference-pose"``. Queries run on an executor (execution.py); this process is the results
files' only writer."""

from __future__ import annotations

import logging
import re
import time
from collections import Counter
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Callable, Iterable

import numpy as np

from .data.dataset import Dataset
from .errors import DatasetError, MissingInputError, UsageError
from .execution import ExecutorOptions, execute
from .model.plane import MapPlane
from .options import setting
from .pose.correspondences import MatchedPoints, argmax_correspondences, matched_points
from .pose.match_terms import DEFAULT_MATCH_OUTLIER_SHARE, DEFAULT_MATCH_SIGMA_PX, MatchTerms
from .pose.nre import (DEFAULT_HALLUCINATION_WEIGHT, DEFAULT_MAP_WEIGHT, NREEstimator, build_correspondences,
                       matches_only_correspondences)
from .pose.ransac import DEFAULT_MAX_ERROR_PX, DEFAULT_MIN_INLIERS, estimate_pose
from .stores.maps import MapsReader, PairMaps
from .stores.pairs import group_by_query
from .stores.results import ResultsWriter, pose_vector

logger = logging.getLogger(__name__)

ESTIMATORS = ("nre", "auto", "lo-ransac", "identity")
FALLBACKS = ("none", "reference-pose")
# NRE: a pose needs this many supporting keypoints (pose/nre.py SUPPORT_NATS), and this share of all
# keypoints. With the shipped weights, 0.3 kept every right pose of 76 on the real HoloLens frames
# (failing 35 of 74 wrong ones) and 9 of 10 on the demo's synthetic scene (failing 10 of 20 wrong);
# 0.4 failed more wrong poses but also 2 and 4 right ones. It belongs to the weights: recalibrate
# when they change (every record keeps support_fraction, and a rejected pose, for that).
DEFAULT_MIN_SUPPORT = 12
DEFAULT_MIN_SUPPORT_FRACTION = 0.3
# NRE: a pose needs this many confident keypoints (pose/nre.py CONFIDENT_PEAK_NATS). Off
# (0) unless the weights carry a calibrated value: the count depends on how peaked a network's maps are.
DEFAULT_MIN_CONFIDENT_SUPPORT = 0
# NRE: a pose needs this share of the peaked keypoints to agree with it (pose/nre.py SHARE_FIT_NATS). Off (0)
# unless the weights carry a calibrated value.
DEFAULT_MIN_CONFIDENT_SHARE = 0.0
ARGMAX_THRESHOLD_CELLS = 1.5  # LO-RANSAC on NeurHal's argmax: threshold in map cells
# LO-RANSAC on NeurHal's argmax (every keypoint gives a correspondence, most of them wrong when the
# maps are diffuse): a pose needs this share of inliers. With the shipped weights 0.2 kept all 79
# right poses of 150 HoloLens queries and failed 37 of the 71 wrong ones; on the demo scene it kept
# 14 of 15 right and failed 10 of 15 wrong. Local-feature matches have no such default: their
# matcher already drops unmatched keypoints.
DEFAULT_ARGMAX_MIN_INLIER_RATIO = 0.2
# The thresholds above belong to the weights: a checkpoint may carry its own calibrated values (its
# "localize_defaults": min_support_fraction, min_confident_support, min_confident_share, argmax_min_inlier_ratio);
# match copies them into maps.h5,
# and localize uses them unless the user gives a value (with_calibrated_thresholds).
# auto: the matches' LO-RANSAC pose is confident with at least this many inliers and this share of
# them; else NRE over maps and matches decides. Measured with the shipped weights and XFeat + LighterGlue
# (docs/fused-estimator.md): at 50 inliers, NRE over both took the 12-49-inlier queries and changed none
# of 141 HoloLens poses for the better (none for the worse) and made 2 of 137 TUM poses worse; at 12,
# LO-RANSAC's own minimum, auto never gives less than the matcher and the maps come in where it fails.
# The share never separated right from wrong poses there; 0.2 is a guard.
DEFAULT_AUTO_MIN_INLIERS = DEFAULT_MIN_INLIERS
DEFAULT_AUTO_MIN_INLIER_RATIO = 0.2
# NRE over maps and matches. A pose passes the support test when its supporting keypoints, as a share
# of the maps' requirement (above), plus its supporting matches, as a share of this count, reach one:
# each kind of evidence in units of its own threshold, so many maps do not raise the bar for matches. With a
# confident-keypoint count or share (min_confident_support, min_confident_share), the maps' share is the smallest
# of their shares of each test.
DEFAULT_MIN_MATCH_SUPPORT = 30
# A query without maps (matches alone under NRE) gets the plane NeurHal would give it: cells of
# 8 query pixels, padded by half the image on each side.
MATCHES_ONLY_STRIDE, MATCHES_ONLY_GAMMA = 8, 0.5


PATH_SETTINGS = ("maps", "matches", "features")  # LocalizeOptions' stores, recorded as absolute paths


@dataclass(frozen=True)
class LocalizeOptions:
    """Every setting of the localize stage, each default written once (the CLI builds its options from these)."""

    estimator: str = setting("nre", "nre: NRE over --maps and/or --matches; auto: LO-RANSAC on --matches when confident, "
                             "else NRE over both; lo-ransac: on --matches, or on the maps' argmax; identity: the first "
                             "reference's pose.", choices=ESTIMATORS)
    p3p_iterations: int = setting(5000, "NRE: P3P-MSAC iterations.", flag="--iterations", low=1)
    top_fraction: float = 0.2
    min_support: int = setting(DEFAULT_MIN_SUPPORT, "NRE: fewer supporting keypoints is a failure.", low=0)
    min_support_fraction: float | None = setting(
        None, "NRE: a smaller share of supporting keypoints is a failure (0 keeps every pose; default: the value "
        f"calibrated on the weights, else {DEFAULT_MIN_SUPPORT_FRACTION}).", low=0.0, high=1.0)
    min_confident_support: int | None = setting(
        None, "NRE: fewer confident keypoints at the pose (maps peaked at 0.37 or more that the pose lands on) is a "
        "failure; with --matches it is the maps' share of the support test (0 keeps every pose; default: the value "
        f"calibrated on the weights, else {DEFAULT_MIN_CONFIDENT_SUPPORT}).", low=0)
    min_confident_share: float | None = setting(
        None, "NRE: a smaller share of the peaked keypoints (maps peaked at 0.37 or more) that the pose lands on within "
        "3 nats is a failure; with --matches it is the maps' share of the support test (0 keeps every pose; default: "
        f"the value calibrated on the weights, else {DEFAULT_MIN_CONFIDENT_SHARE:g}).", low=0.0, high=1.0)
    ransac_max_error_px: float | None = setting(
        None, f"LO-RANSAC max error (px); default {DEFAULT_MAX_ERROR_PX:g} px on --matches, {ARGMAX_THRESHOLD_CELLS} map "
        "cells on NeurHal's argmax.", flag="--ransac-threshold", low=0.0, low_open=True)
    ransac_min_inliers: int = setting(DEFAULT_MIN_INLIERS, "LO-RANSAC: fewer inliers is a failure.", flag="--min-inliers", low=3)
    ransac_min_inlier_ratio: float | None = setting(
        None, "LO-RANSAC: a smaller share of inliers is a failure (default on NeurHal's argmax: the value calibrated "
        f"on the weights, else {DEFAULT_ARGMAX_MIN_INLIER_RATIO}; none on --matches).", flag="--min-inlier-ratio", low=0.0, high=1.0)
    seed: int = setting(0, "Random seed of the sampling.")
    # NRE: also refine from the LO-RANSAC pose on the maps' argmax and keep the lower NRE. Off by
    # default: with the shipped weights it changed recall by +1 query of 150 (HoloLens) and -1 of 30
    # (demo scene), and took 1.9x the time on the demo scene.
    ransac_start: bool = setting(False, "NRE: also refine from the LO-RANSAC pose on the maps' argmax; the lower NRE wins.")
    maps: Path | None = setting(None, "maps.h5 from match.", kind="path")
    matches: Path | None = setting(None, "Local-feature matches.h5 (hloc layout): alone for lo-ransac; with or without "
                                   "--maps for nre and auto.", kind="path")
    features: Path | None = setting(None, "features.h5 of --matches (default: MATCHES-features.h5).", kind="path")
    match_sigma_px: float = setting(DEFAULT_MATCH_SIGMA_PX, "NRE with --matches: a match's noise, the sigma of its "
                                    "Gaussian map (measured on XFeat).", low=0.0, low_open=True)
    match_outlier_share: float = DEFAULT_MATCH_OUTLIER_SHARE  # and its uniform floor
    map_weight: float = setting(DEFAULT_MAP_WEIGHT, "NRE with --matches: the maps' NLL is scaled by this beside the "
                                "matches'.", low=0.0)
    hallucination_weight: float | None = setting(
        None, "NRE: the NLL of keypoints whose map is not peaked (below 0.37: hidden or out of view, placed by "
        "hallucination) is scaled by this (1 weighs every keypoint alike; default: the value calibrated on the weights, "
        f"else {DEFAULT_HALLUCINATION_WEIGHT:g}).", low=0.0, high=1.0)
    min_match_support: int = setting(DEFAULT_MIN_MATCH_SUPPORT, "NRE with --matches: this many supporting matches pass "
                                     "the support test alone (with fewer, supporting keypoints make up the rest).", low=1)
    auto_min_inliers: int = setting(DEFAULT_AUTO_MIN_INLIERS, "auto: the matches' LO-RANSAC pose is confident with this "
                                    "many inliers.", low=3)
    auto_min_inlier_ratio: float = DEFAULT_AUTO_MIN_INLIER_RATIO
    # auto: refine a confident pose jointly with the maps. Off: with the shipped weights it made 4 of 141
    # HoloLens poses worse (3 no longer right at (0.25 m, 5 deg), 1 no longer at (1.5 m, 20 deg)) and 1 of
    # 137 TUM poses (no longer right at (0.25 m, 5 deg)), and 1 HoloLens pose better.
    auto_joint_refinement: bool = setting(False, "auto: refine a confident pose jointly with the maps (kept only where "
                                          "the matches fit it no worse).")
    fallback: str = setting("none", "reference-pose: a query that fails gets its first reference's pose, marked prior "
                            "in its record (evaluate scores it apart).", choices=FALLBACKS)

    def __post_init__(self) -> None:
        for name in PATH_SETTINGS:  # a str from a notebook is the same store as a Path
            if isinstance(getattr(self, name), str):
                object.__setattr__(self, name, Path(getattr(self, name)))


@dataclass
class LocalizeSummary:
    localized: int = 0
    failed: dict[str, str] = field(default_factory=dict)
    priors: int = 0  # failed queries given their reference's pose (fallback), also counted in failed
    skipped: int = 0
    seconds: float = 0.0
    paths: Counter = field(default_factory=Counter)  # auto: queries per path ("matches", "nre")

    def lines(self, output: Path) -> list[str]:
        """The run in a few lines: counts, auto's paths and the five commonest kinds of failure, each with one
        example (reasons that differ only in their numbers are one kind)."""
        priors = f" ({self.priors} given their reference's pose)" if self.priors else ""
        out = [f"{self.localized} queries localized, {len(self.failed)} failed{priors}, {self.skipped} already in {output} "
               f"({self.seconds:.1f} s)"]
        if self.paths:
            out.append(f"  auto: {self.paths['matches']} took the matches' LO-RANSAC pose, {self.paths['nre']} NRE over "
                       "the maps and the matches")
        kinds = Counter(failure_kind(reason) for reason in self.failed.values())
        example = {failure_kind(reason): reason for reason in reversed(list(self.failed.values()))}
        return out + [f"  failed {n}x: {kind}{failure_example(kind, example[kind], self.failed.values())}"
                      for kind, n in kinds.most_common(5)]


def failure_example(kind: str, reason: str, reasons: Iterable[str]) -> str:
    """What a summary line adds to a failure kind: one reason's detail, the kind said once ("low support (e.g. 9 <
    12 keypoints)"), and where the kind stands N for one number, that number's range ("only N inliers (N 4-11; e.g.
    only 6 inliers (< 12))")."""
    if reason == kind:
        return ""
    if kind.split().count("N") == 1:
        numbers = [float(NUMBER.search(r.split(" (", 1)[0]).group()) for r in reasons if failure_kind(r) == kind]
        low, high = min(numbers), max(numbers)
        return f" (N {low:g}{f'-{high:g}' if high > low else ''}; e.g. {reason})"
    rest = reason[len(kind):].strip()
    return f" (e.g. {rest[1:-1] if rest.startswith('(') and rest.endswith(')') and rest.count('(') == 1 else reason})"


NUMBER = re.compile(r"\d+(?:\.\d+)?")


def failure_kind(reason: str) -> str:
    """A failure reason without its numbers: the text before its first parenthesis, a number left there as N
    ("low support (9 < 12 keypoints)" -> "low support"; "only 6 inliers (< 12)" -> "only N inliers")."""
    return NUMBER.sub("N", reason.split(" (", 1)[0])


def check_options(options: LocalizeOptions) -> None:
    """Options that do not go together are a UsageError, before any data is read."""
    if options.estimator not in ESTIMATORS:
        raise UsageError(f"unknown estimator {options.estimator!r}; known: {', '.join(ESTIMATORS)}")
    if options.fallback not in FALLBACKS:
        raise UsageError(f"unknown fallback {options.fallback!r}; known: {', '.join(FALLBACKS)}")
    if options.matches is not None and options.estimator == "identity":
        raise UsageError("the identity estimator uses no matches (--matches)")
    if options.matches is not None and options.maps is not None and options.estimator == "lo-ransac":
        raise UsageError("lo-ransac takes --maps or --matches, not both: NRE and auto use both")
    if options.estimator != "identity" and options.maps is None and options.matches is None:
        raise UsageError(f"estimator {options.estimator} needs --maps or --matches (or both)")
    if options.estimator == "auto" and options.matches is None:
        raise UsageError("estimator auto needs --matches (with --maps, or alone)")


def localize(
    references: Dataset,
    queries: Dataset,
    pairs: list[tuple[str, str]],
    output: str | Path,
    options: LocalizeOptions = LocalizeOptions(),
    executor: ExecutorOptions | None = None,
    progress: Callable[[int, int], None] | None = None,
) -> LocalizeSummary:
    """The localize stage: a pose per query of ``pairs`` from ``options.maps`` and/or ``options.matches``
    into the results file ``output`` (+ one JSON record per query); resumable, one writer."""
    maps = options.maps
    check_options(options)
    if options.matches is not None:
        from .naming import features_path_for
        from .stores.matches import check_match_store

        options = replace(options, features=Path(options.features or features_path_for(options.matches)))
        check_match_store(options.matches, options.features)
    calibrated, maps_weights = {}, None
    if maps is not None:
        with MapsReader(maps) as reader:  # a missing or foreign store is one clear error before any work
            calibrated = check_calibrated_thresholds(reader.attrs.get("localize_defaults") or {}, maps)
            maps_weights = reader.attrs.get("weights_id")
    options = with_calibrated_thresholds(options, calibrated)
    groups = group_by_query(pairs)
    with ResultsWriter(output, results_settings(options, maps_weights)) as writer:
        return _localize_all(references, queries, groups, writer, maps, options, progress, executor)


def results_settings(options: LocalizeOptions, maps_weights: str | None) -> dict:
    """Everything that changes a pose, as the results' settings file records it (paths made absolute)."""
    settings = {k: (str(Path(v).resolve()) if isinstance(v, (Path, str)) and k in PATH_SETTINGS and v else v)
                for k, v in asdict(options).items()}
    settings.update(maps_weights_id=maps_weights)
    return settings


def _localize_all(references, queries, groups, writer: ResultsWriter, maps, options: LocalizeOptions, progress, executor):
    output = writer.path
    other = {rec.get("estimator") for rec in writer.done.values()} - {options.estimator}
    if other:  # results from before settings files were written
        raise DatasetError(output, f"holds results of estimator {sorted(other)[0]}; resuming it with {options.estimator} "
                           "would mix them: use another --output")
    for q, refs in groups.items():
        done = writer.done.get(q)
        if done is not None and done.get("references") != list(refs):
            raise DatasetError(output, f"localized query {q} against {done.get('references')}, the pairs now give "
                               f"{list(refs)}; resuming would mix them: use another --output")
    # a query that failed because its maps or matches were not written yet is tried again
    final = {q for q, rec in writer.done.items() if not rec.get("retry")}
    summary = LocalizeSummary(skipped=sum(q in final for q in groups))
    todo = [(q, tuple(refs)) for q, refs in groups.items() if q not in final]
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
        if pose is None and not record.get("retry") and options.fallback == "reference-pose" and refs[0] in references \
                and references[refs[0]].has_pose:
            # the batch delivers a pose for every query but those still waiting for their input; evaluate keeps
            # these apart (record "prior")
            pose = references[refs[0]].cam_from_world.copy()
            record.update(status="prior", prior=True, prior_reference=refs[0])
            summary.priors += 1
        writer.add(record, pose)
        if record["status"] != "ok":
            summary.failed[q] = record.get("reason", "failed")
        else:
            summary.localized += 1
        if record.get("path"):
            summary.paths[record["path"]] += 1
        finished += 1
        if progress:
            progress(finished, len(groups))
    summary.seconds = time.perf_counter() - started
    return summary


# What a checkpoint's localize_defaults may hold: each value's type and range, the same as its option's.
CALIBRATED_RANGES = {"min_support_fraction": (float, 0.0, 1.0), "min_confident_support": (int, 0, None),
                     "min_confident_share": (float, 0.0, 1.0), "argmax_min_inlier_ratio": (float, 0.0, 1.0),
                     "hallucination_weight": (float, 0.0, 1.0)}


def check_calibrated_thresholds(calibrated: object, where: str | Path) -> dict:
    """``calibrated`` (a checkpoint's or maps.h5's localize_defaults) if every value is a number in its option's range;
    else a DatasetError naming ``where``. Keys of a later version are kept and unread."""
    if not isinstance(calibrated, dict):
        raise DatasetError(where, f"localize_defaults must be a table of thresholds; got {type(calibrated).__name__}")
    for key, value in calibrated.items():
        if key not in CALIBRATED_RANGES:
            continue
        kind, low, high = CALIBRATED_RANGES[key]
        number = isinstance(value, (int, float)) and not isinstance(value, bool) and bool(np.isfinite(value))
        if not number or (kind is int and value != int(value)) or value < low or (high is not None and value > high):
            wanted = f"{'an integer' if kind is int else 'a number'} from {low:g}" + (f" to {high:g}" if high is not None else " up")
            raise DatasetError(where, f"localize_defaults {key} is {value!r}; it must be {wanted}")
    return calibrated


def with_calibrated_thresholds(options: LocalizeOptions, calibrated: dict) -> LocalizeOptions:
    """``options`` with every threshold left unset taken from the weights' calibration, else the module default."""
    support = options.min_support_fraction
    if support is None:
        support = float(calibrated.get("min_support_fraction", DEFAULT_MIN_SUPPORT_FRACTION))
    confident = options.min_confident_support
    if confident is None:
        confident = int(calibrated.get("min_confident_support", DEFAULT_MIN_CONFIDENT_SUPPORT))
    share = options.min_confident_share
    if share is None:
        share = float(calibrated.get("min_confident_share", DEFAULT_MIN_CONFIDENT_SHARE))
    ratio = options.ransac_min_inlier_ratio
    if ratio is None and options.matches is None:  # local-feature matches have no inlier-share default
        ratio = float(calibrated.get("argmax_min_inlier_ratio", DEFAULT_ARGMAX_MIN_INLIER_RATIO))
    hallucination = options.hallucination_weight
    if hallucination is None:
        hallucination = float(calibrated.get("hallucination_weight", DEFAULT_HALLUCINATION_WEIGHT))
    return replace(options, min_support_fraction=support, min_confident_support=confident, min_confident_share=share,
                   ransac_min_inlier_ratio=ratio, hallucination_weight=hallucination)


class QueryLocalizer:
    """Estimates one query's pose from its references; picklable, opening its stores once per worker
    (read-only, so any number of workers read the same maps.h5)."""

    def __init__(self, references: Dataset, queries: Dataset, maps: str | Path | None, options: LocalizeOptions):
        self.references, self.queries, self.maps, self.options = references, queries, maps, options
        self.reader = None
        self.estimator = NREEstimator(options.p3p_iterations, options.top_fraction, seed=options.seed,
                                      map_weight=options.map_weight,
                                      hallucination_weight=DEFAULT_HALLUCINATION_WEIGHT if options.hallucination_weight is None
                                      else options.hallucination_weight)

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
        except MissingInputError as err:  # not final: a later run tries the query again
            pose, details = None, {"status": "failed", "reason": str(err), "retry": True}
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
    if options.estimator == "lo-ransac" and options.matches is not None:
        return _localize_from_matches(q, query, refs, ref_frames, options)
    available = [(r, f) for r, f in zip(refs, ref_frames) if reader is not None and (q, r) in reader]
    if not available and reader is not None:  # given maps, none for this query yet: wait, do not pose without them
        raise MissingInputError(reader.path, f"has no maps for query {q} yet (run match first; a rerun tries it again)")
    pair_maps = reader.read_batch([(q, r) for r, _ in available]) if available else []
    frames = [f for _, f in available]
    details = {"references_used": [r for r, _ in available]}
    if options.estimator == "lo-ransac":
        result, threshold = _argmax_ransac(pair_maps, frames, query, options)
        details.update(threshold_px=round(threshold, 3), timings={"total_s": round(result.seconds, 4)})
        return _ransac_outcome(result, details, options.ransac_min_inlier_ratio)  # resolved by with_calibrated_thresholds
    matched = matched_points(options.matches, options.features, q, refs, ref_frames) if options.matches is not None else None
    if matched is not None and not matched.references:  # given matches, none for this query yet: wait for them
        raise MissingInputError(options.matches, f"has no matches for query {q} yet (a rerun tries it again)")
    return _localize_nre(query, pair_maps, frames, matched, estimator, options, details)


def _localize_from_matches(q, query, refs, ref_frames, options):
    matched = matched_points(options.matches, options.features, q, refs, ref_frames)
    if not matched.references:
        raise MissingInputError(options.matches, f"has no matches for query {q} yet (a rerun tries it again)")
    result = _matches_ransac(matched, query, options)
    details = {"references_used": matched.references, "timings": {"total_s": round(result.seconds, 4)}}
    if matched.without_depth:
        details["matches_without_depth"] = matched.without_depth
    return _ransac_outcome(result, details, options.ransac_min_inlier_ratio or 0.0)


def _matches_ransac(matched: MatchedPoints, query, options):
    return estimate_pose(matched.pixels, matched.points3d, query.K, query.image_size,
                         options.ransac_max_error_px or DEFAULT_MAX_ERROR_PX, options.ransac_min_inliers, options.seed)


def _match_terms(matched: MatchedPoints, K_C: np.ndarray, K_query: np.ndarray, options) -> MatchTerms:
    """The matches on the query's map plane (pose/match_terms.py), their noise converted to cells."""
    Kp = K_C @ K_query
    return MatchTerms(matched.points3d, np.tile([Kp[0, 0], Kp[1, 1], Kp[0, 2], Kp[1, 2]], (len(matched.points3d), 1)),
                      matched.pixels @ K_C[:2, :2].T + K_C[:2, 2], options.match_sigma_px * float(K_C[0, 0]),
                      options.match_outlier_share)


def _localize_nre(query, pair_maps: list[PairMaps], frames: list, matched: MatchedPoints | None, estimator: NREEstimator,
                  options, details: dict):
    """NRE over the maps and the matches (either may be missing); ``auto`` first tries the matches' LO-RANSAC."""
    if matched is not None:
        details["references_matched"] = matched.references
        details["matches_without_depth"] = matched.without_depth
    has_matches = matched is not None and len(matched.pixels) >= 4
    ransac = _matches_ransac(matched, query, options) if has_matches else None
    if options.estimator == "auto":
        confident = ransac is not None and ransac.cam_from_world is not None and \
            ransac.inliers >= options.auto_min_inliers and ransac.inliers >= options.auto_min_inlier_ratio * ransac.correspondences
        inliers = 0 if ransac is None else ransac.inliers
        share = inliers / max(ransac.correspondences, 1) if ransac is not None else 0.0
        details.update(path="matches" if confident else "nre",
                       path_reason=f"{inliers} match inliers, share {share:.2f} "
                                   f"({'>=' if confident else 'below'} {options.auto_min_inliers} and {options.auto_min_inlier_ratio:g})")
    if pair_maps:
        K_C, plane_size, log_omega = pair_maps[0].K_C, pair_maps[0].plane_size, float(pair_maps[0].log_omega)
    else:
        w, h = query.image_size
        s = MATCHES_ONLY_STRIDE
        plane = MapPlane((w, h), s, (int(round(MATCHES_ONLY_GAMMA * w / s)), int(round(MATCHES_ONLY_GAMMA * h / s))))
        K_C, plane_size, log_omega = plane.K_C, plane.size, float(np.log(plane.cells + 1))
    terms = _match_terms(matched, K_C, query.K, options) if has_matches else None
    if pair_maps:
        corr = build_correspondences(pair_maps, frames, query.K, terms)
    elif terms is not None:
        corr = matches_only_correspondences(terms, plane_size, log_omega)
    else:
        raise DatasetError(options.matches, "has no matches with reference depth for this query, and there are no maps")
    if options.estimator == "auto" and details["path"] == "matches":
        return _confident_matches_pose(ransac, corr, estimator, options, details)
    extra = [ransac.cam_from_world] if ransac is not None and ransac.cam_from_world is not None else []
    if options.ransac_start and pair_maps:
        start, _ = _argmax_ransac(pair_maps, frames, query, options)
        extra.append(start.cam_from_world)
    result = estimator.estimate(corr, extra_starts=extra)
    _nre_details(details, result)
    if result.cam_from_world is None:
        return None, {**details, "status": "failed", "reason": result.status}
    needed = max(options.min_support, int(np.ceil(options.min_support_fraction * result.keypoints)))
    confident, share = options.min_confident_support or 0, options.min_confident_share or 0.0
    if not result.matches:
        if result.support < needed:
            return _rejected(details, f"low support ({result.support} < {needed} keypoints)", result.cam_from_world)
        if result.confident_support < confident:
            return _rejected(details, f"few confident keypoints ({result.confident_support} < {confident})",
                             result.cam_from_world)
        if result.confident_share < share:
            return _rejected(details, f"few peaked keypoints agree ({result.peaked_agreeing} of {result.peaked}, "
                             f"{result.confident_share:.2f} < {share:g})", result.cam_from_world)
        return result.cam_from_world, {**details, "status": "ok"}
    maps_share = (result.support / needed if needed else 1.0) if result.keypoints else 0.0
    if confident and result.keypoints:  # the maps' share is that of their weakest test
        maps_share = min(maps_share, result.confident_support / confident)
    if share and result.keypoints:
        maps_share = min(maps_share, result.confident_share / share)
    evidence = maps_share + result.match_support / options.min_match_support
    if evidence >= 1.0:
        return result.cam_from_world, {**details, "status": "ok"}
    tests = [f"{result.support} supporting keypoints of {needed} needed"]
    tests += [f"{result.confident_support} confident of {confident}"] if confident else []
    tests += [f"a peaked share of {result.confident_share:.2f} of {share:g}"] if share else []
    reason = (f"low support (maps {maps_share:.2f} of their threshold: {', '.join(tests)}; matches "
              f"{result.match_support / options.min_match_support:.2f}: {result.match_support} supporting of "
              f"{options.min_match_support}; {evidence:.2f} in all, 1 needed)")
    if options.estimator == "auto" and ransac is not None and ransac.cam_from_world is not None:
        # the matches' pose passed LO-RANSAC's own test (its minimum inliers): auto never gives less than the matcher
        details.update(path="matches", path_reason=f"{details['path_reason']}; NRE over both: {reason}; LO-RANSAC's "
                       f"{ransac.inliers} inliers pass its minimum {options.ransac_min_inliers}",
                       rejected_pose=[round(v, 8) for v in pose_vector(result.cam_from_world)])
        return _confident_matches_pose(ransac, corr, estimator, replace(options, auto_joint_refinement=False), details)
    return _rejected(details, reason, result.cam_from_world)


def _confident_matches_pose(ransac, corr, estimator: NREEstimator, options, details: dict):
    """auto's confident path: the matches' LO-RANSAC pose, accepted without the support test. With
    ``auto_joint_refinement`` it is refined jointly with the maps at the finest scale, the refinement
    kept only where the matches fit it no worse (where the matches leave a direction loose, few of them
    in one corner of a low-overlap view, the maps would pull the pose along it)."""
    pose = ransac.cam_from_world
    score = estimator.evaluate(corr, pose)
    refinement = "off"
    if options.auto_joint_refinement:
        refined = estimator.refine(corr, pose, sigmas=estimator.sigmas[-1:])
        at_refined = estimator.evaluate(corr, refined)
        refinement = "kept" if at_refined.match_cost <= score.match_cost else "dropped"
        if refinement == "kept":
            pose, score = refined, at_refined
    details.update(inliers=ransac.inliers, correspondences=ransac.correspondences,
                   inlier_ratio=round(ransac.inliers / max(ransac.correspondences, 1), 4), joint_refinement=refinement,
                   cost=score.cost, support=score.support, keypoints=len(corr.points3d), match_support=score.match_support,
                   matches=corr.match_count, support_fraction=round(score.support / max(len(corr.points3d), 1), 4),
                   start="matches-lo-ransac")
    details.pop("timings", None)  # those of the NRE run whose pose this is not, if any
    return pose, {**details, "status": "ok"}


def _nre_details(details: dict, result) -> None:
    details.update(cost=result.cost, support=result.support, confident_support=result.confident_support,
                   peaked=result.peaked, confident_share=round(result.confident_share, 4),
                   keypoints=result.keypoints, start=result.start,
                   support_fraction=round(result.support / max(result.keypoints, 1), 4),
                   timings={k: round(v, 4) for k, v in result.timings.items()})
    if result.matches:
        details.update(match_support=result.match_support, matches=result.matches)


def _argmax_ransac(pair_maps: list[PairMaps], frames: list, query, options: LocalizeOptions):
    """NeurHal + LO-RANSAC: pycolmap on the maps' argmax; (result, threshold in query pixels)."""
    pts2d, pts3d = argmax_correspondences(pair_maps, frames)
    # an argmax is only known to a map cell: the threshold is in cells unless one is given
    cell_px = 1.0 / pair_maps[0].K_C[0, 0]
    threshold = options.ransac_max_error_px or ARGMAX_THRESHOLD_CELLS * cell_px
    return estimate_pose(pts2d, pts3d, query.K, query.image_size, threshold, options.ransac_min_inliers, options.seed), threshold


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
