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
from .errors import DatasetError, MissingInputError, OtherSettingsError, UsageError
from .estimators import SHIPPED_ESTIMATORS, QueryInputs, estimator_class
from .estimators.lo_ransac import ARGMAX_THRESHOLD_CELLS
from .estimators.nre import ARGMAX_AGREEMENT_DEG, ARGMAX_AGREEMENT_M
from .execution import ExecutorOptions, execute
from .options import setting
from .pose.match_terms import DEFAULT_MATCH_OUTLIER_SHARE, DEFAULT_MATCH_SIGMA_PX
from .pose.nre import DEFAULT_HALLUCINATION_WEIGHT, DEFAULT_MAP_WEIGHT, DEFAULT_P3P_ITERATIONS, DEFAULT_TOP_FRACTION
from .pose.ransac import DEFAULT_MAX_ERROR_PX, DEFAULT_MIN_INLIERS
from .stores.maps import MapsReader
from .stores.pairs import group_by_query
from .stores.results import ResultsWriter

logger = logging.getLogger(__name__)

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


PATH_SETTINGS = ("maps", "matches", "features")  # LocalizeOptions' stores, recorded as absolute paths


@dataclass(frozen=True)
class LocalizeOptions:
    """Every setting of the localize stage, each default written once (the CLI builds its options from these)."""

    estimator: str = setting("nre", "nre: NRE over --maps and/or --matches; auto: LO-RANSAC on --matches when confident, "
                             "else NRE over both; lo-ransac: on --matches, or on the maps' argmax; identity: the first "
                             "reference's pose.", choices=SHIPPED_ESTIMATORS)
    p3p_iterations: int = setting(DEFAULT_P3P_ITERATIONS, "NRE: P3P-MSAC iterations.", flag="--iterations", low=1)
    top_fraction: float = DEFAULT_TOP_FRACTION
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
    # On by default: on the HoloLens validation half it gave one more right pose and no wrong one (estimators/nre.py).
    argmax_agreement: bool = setting(True, "NRE over maps: a pose with enough supporting keypoints that fails the "
                                     "confident count or share is given where LO-RANSAC on the maps' argmax (passing its "
                                     f"inlier share) lands within {ARGMAX_AGREEMENT_M:g} m and {ARGMAX_AGREEMENT_DEG:g} deg "
                                     "of it.")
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
    # On by default for what it removes (a double count), not for a win: on the HoloLens validation half the stage 10
    # branch kept its right poses (one more given, 1.52 m off), the shipped stage 9 maps their poses (pose/shared_prior.py).
    divide_shared_prior: bool = setting(True, "NRE: divide each hidden keypoint's map, off the query image, by the mean "
                                        "of its pair's hidden maps (the prior they share, which NRE would otherwise "
                                        "count once per keypoint).")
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
    estimator = estimator_class(options.estimator)  # an unknown name is a UsageError naming the known ones
    if options.fallback not in FALLBACKS:
        raise UsageError(f"unknown fallback {options.fallback!r}; known: {', '.join(FALLBACKS)}")
    estimator.check_options(options)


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


def estimator_settings() -> frozenset[str]:
    """The settings some shipped estimator reads as its own (Estimator.reads): those a run records only if its
    estimator reads them."""
    return frozenset().union(*(estimator_class(name).reads or () for name in SHIPPED_ESTIMATORS))


def results_settings(options: LocalizeOptions, maps_weights: str | None) -> dict:
    """Everything that changes a pose with this estimator, as the results' settings file records it (paths made
    absolute)."""
    reads = estimator_class(options.estimator).reads
    unread = frozenset() if reads is None else estimator_settings() - reads
    settings = {k: (str(Path(v).resolve()) if isinstance(v, (Path, str)) and k in PATH_SETTINGS and v else v)
                for k, v in asdict(options).items() if k not in unread}
    settings.update(maps_weights_id=maps_weights)
    return settings


def _localize_all(references, queries, groups, writer: ResultsWriter, maps, options: LocalizeOptions, progress, executor):
    output = writer.path
    other = {rec.get("estimator") for rec in writer.done.values()} - {options.estimator}
    if other:  # results from before settings files were written
        raise OtherSettingsError(output, f"holds results of estimator {sorted(other)[0]}, this run has "
                                 f"{options.estimator}; resuming would mix them", "use another --output")
    for q, refs in groups.items():
        done = writer.done.get(q)
        if done is not None and done.get("references") != list(refs):
            raise OtherSettingsError(output, f"localized query {q} against {done.get('references')}, the pairs now "
                                     f"give {list(refs)}; resuming would mix them", "use another --output")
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
    """Estimates one query's pose from its references with the registered estimator (estimators/); picklable,
    opening its stores once per worker (read-only, so any number of workers read the same maps.h5)."""

    def __init__(self, references: Dataset, queries: Dataset, maps: str | Path | None, options: LocalizeOptions):
        self.references, self.queries, self.maps, self.options = references, queries, maps, options
        self.reader = None
        self.estimator = estimator_class(options.estimator)(options)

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
            pose, details = self.estimator.estimate(self.inputs(q, list(refs)))
        except MissingInputError as err:  # not final: a later run tries the query again
            pose, details = None, {"status": "failed", "reason": str(err), "retry": True}
        except DatasetError as err:
            pose, details = None, {"status": "failed", "reason": str(err)}
        details["seconds"] = round(time.perf_counter() - t0, 4)
        return pose, details

    def inputs(self, q: str, refs: list[str]) -> QueryInputs:
        """The query's inputs for the estimator; a DatasetError where a frame the pairs name is not in its dataset."""
        if q not in self.queries:
            raise DatasetError(self.queries.root, f"query {q} is not in the dataset")
        missing = [r for r in refs if r not in self.references]
        if missing:
            raise DatasetError(self.references.root, f"reference {missing[0]} is not in the dataset")
        return QueryInputs(q, self.queries[q], refs, [self.references[r] for r in refs], self.reader, self.options)
