"""Checking RGB-D ground truth against the images: do a pair's poses and depth agree with what a local
matcher sees? Tracking that drifts (the HoloLens walk on its revisits) gives pairs whose poses
disagree with their own images; every score and threshold measured on them is skewed.

For a pair (query, reference), the reference's matched keypoints with valid depth are warped into
the query with the ground-truth depth and poses; a match agrees when it lands within ``tolerance``
pixels of the warp. A pair is *inconsistent* when enough matches exist and too few agree,
*untestable* when the matcher finds too few, *consistent* otherwise. Inconsistent needs the matches to
be coherent too: most of them must fit one essential matrix, or the matcher found noise, and such a pair
is untestable (on 12 motion-blurred TUM pairs DISK + LightGlue returned 20-35 matches, 0-3 of them on the
warp and 18-44% on one essential matrix; on the pairs XFeat flags with hundreds of matches, 135-586 DISK
matches of which 59-87% fit one). With a second matcher, a pair the first leaves untestable is asked
again: matchers fail on different pairs (on the HoloLens walk's 2-10% overlap pairs XFeat left 7 of 10
untestable, DISK + LightGlue 3 of them), and the report says whose verdict each line is.
"""

from __future__ import annotations

import logging
from collections import Counter
from dataclasses import dataclass
from pathlib import Path
from typing import Iterable, Sequence

import numpy as np

from .data.dataset import Dataset
from .data.frame import Frame
from .errors import DatasetError
from .geometry import relative_pose, warp
from .matchers import LOCAL_MATCHERS
from .options import setting
from .stores.pairs import Pair
from .stores.atomic import TextKind, check_replaceable, columns_problem, write_text_atomic

logger = logging.getLogger(__name__)

CONSISTENT, INCONSISTENT, UNTESTABLE = "consistent", "inconsistent", "untestable"
NO_SECOND_MATCHER = "none"


@dataclass(frozen=True)
class PoseCheckOptions:
    matcher: str = setting("xfeat", "Local matcher whose matches are checked.", choices=LOCAL_MATCHERS)
    max_keypoints: int = setting(2048, "Keypoint budget of the matcher.", low=1)
    tolerance_px: float = setting(8.0, "Pixels (at the images' resolution) within which a match agrees with the "
                                  "depth+pose warp.", flag="--tolerance", low=0.0, low_open=True)
    min_matches: int = setting(20, "Fewer matches with depth: the pair is untestable.", low=1)
    min_agreeing_share: float = setting(0.2, "Below this share of agreeing matches the pair is inconsistent.",
                                        flag="--min-share", low=0.0, high=1.0)
    min_coherent_share: float = setting(0.5, "A pair is inconsistent only when at least this share of its matches fit "
                                        "one essential matrix (within 2 px): matches that fit no rigid motion are the "
                                        "matcher's noise, and the pair is untestable.", low=0.0, high=1.0)
    second_matcher: str = setting(NO_SECOND_MATCHER, "Local matcher asked about the pairs the first leaves untestable "
                                  f"({NO_SECOND_MATCHER!r}: none).", choices=(NO_SECOND_MATCHER, *LOCAL_MATCHERS))


@dataclass(frozen=True)
class PairCheck:
    query: str
    reference: str
    matches: int  # matches whose reference keypoint has valid depth
    agreeing: int
    coherent: float  # share of the matches that fit one essential matrix (nan: too few to fit)
    verdict: str
    matcher: str  # whose matches these are

    @property
    def share(self) -> float:
        return self.agreeing / self.matches if self.matches else float("nan")


def agreeing_matches(query: Frame, reference: Frame, ref_points: np.ndarray, query_points: np.ndarray,
                     tolerance_px: float) -> tuple[int, int]:
    """(matches with valid reference depth, of them those whose warp lands within tolerance of their match).

    Points are in pixels of each frame's own resolution."""
    # The depth measured at the nearest pixel, not pose.correspondences.sample_depth: that one fills a hole from a
    # valid neighbour, and on the HoloLens grid of holes it judges 5 more of the 150 README pairs
    # (113 consistent / 12 inconsistent / 25 untestable against 111 / 9 / 30) on borrowed depth.
    depth = reference.load_depth()
    h, w = depth.shape
    cols = np.clip(np.round(ref_points[:, 0]).astype(int), 0, w - 1)
    rows = np.clip(np.round(ref_points[:, 1]).astype(int), 0, h - 1)
    d = depth[rows, cols]
    ok = np.isfinite(d) & (d > 0)
    if not ok.any():
        return 0, 0
    T = relative_pose(query.cam_from_world, reference.cam_from_world)
    uv, z = warp(ref_points[ok], d[ok], reference.intrinsics(), query.intrinsics(), T)
    with np.errstate(invalid="ignore"):
        close = (z > 1e-6) & (np.linalg.norm(uv - query_points[ok], axis=1) <= tolerance_px)
    return int(ok.sum()), int(close.sum())


COHERENCE_PX = 2.0  # a match fits the essential matrix within this many query pixels
MIN_ESSENTIAL_MATCHES = 8


def coherent_share(query: Frame, reference: Frame, ref_points: np.ndarray, query_points: np.ndarray) -> float:
    """The share of matches (pixels of each frame's own resolution) that fit one essential matrix (MAGSAC,
    within COHERENCE_PX), whatever the poses say; nan with too few matches to fit one."""
    import cv2

    if len(ref_points) < MIN_ESSENTIAL_MATCHES:
        return float("nan")
    K_query = query.intrinsics()
    normalised = [cv2.undistortPoints(p.reshape(-1, 1, 2), K, None).reshape(-1, 2)
                  for p, K in ((ref_points, reference.intrinsics()), (query_points, K_query))]
    try:
        E, inliers = cv2.findEssentialMat(*normalised, np.eye(3), cv2.USAC_MAGSAC, 0.999, COHERENCE_PX / K_query[0, 0])
    except cv2.error:  # USAC asserts on some degenerate samples: no rigid motion found
        return 0.0
    return float(inliers.mean()) if E is not None and inliers is not None else 0.0


def verdict(matches: int, agreeing: int, coherent: float, options: PoseCheckOptions) -> str:
    if matches < options.min_matches:
        return UNTESTABLE
    if agreeing >= options.min_agreeing_share * matches:
        return CONSISTENT
    return INCONSISTENT if coherent >= options.min_coherent_share else UNTESTABLE


class PoseChecker:
    """Checks pairs of one query set against one reference set; features are extracted once per frame."""

    def __init__(self, queries: Dataset, references: Dataset, options: PoseCheckOptions = PoseCheckOptions()):
        from .matchers import MatcherSpec

        for ds in {id(queries): queries, id(references): references}.values():
            if any(not f.has_pose for f in ds.frames):
                raise DatasetError(ds.root, "checking poses needs a pose for every frame")
        self.queries, self.references, self.options = queries, references, options
        for name in {options.matcher, options.second_matcher} - {NO_SECOND_MATCHER}:
            MatcherSpec(name).check_installed()  # both, before any pair: a missing extra is one clear error
        # match's worker: its matcher and per-image feature cache, at the images' own resolution
        self.worker = self._worker(options.matcher)
        self.second_worker = None  # built when a pair first needs the second matcher

    def _worker(self, matcher: str):
        from .matchers import MatcherSpec
        from .matchers.worker import LocalMatchWorker

        return LocalMatchWorker(self.references, self.queries, MatcherSpec(matcher, self.options.max_keypoints), None)

    def check(self, query_name: str, reference_name: str) -> PairCheck:
        reference = self.references[reference_name]
        if not reference.has_depth:
            raise DatasetError(reference.color_path, "reference has no depth to warp with")
        first = self._check_with(self.worker, query_name, reference_name)
        second = self.options.second_matcher
        if first.verdict != UNTESTABLE or second in (NO_SECOND_MATCHER, self.options.matcher):
            return first
        if self.second_worker is None:
            self.second_worker = self._worker(second)
        again = self._check_with(self.second_worker, query_name, reference_name)
        return again if again.verdict != UNTESTABLE else first

    def _check_with(self, worker, query_name: str, reference_name: str) -> PairCheck:
        query, reference = self.queries[query_name], self.references[reference_name]
        (fq, _), (fr, _) = worker.describe(query_name, query), worker.describe(reference_name, reference)
        matches0, _ = worker.matcher.match(fr, fq)  # reference -> query: the reference has the depth
        m = matches0 >= 0
        ref_points, query_points = fr.keypoints[m].astype(np.float64), fq.keypoints[matches0[m]].astype(np.float64)
        n, agree = agreeing_matches(query, reference, ref_points, query_points, self.options.tolerance_px)
        coherent = coherent_share(query, reference, ref_points, query_points)
        return PairCheck(query_name, reference_name, n, agree, coherent, verdict(n, agree, coherent, self.options),
                         worker.spec.name)


@dataclass
class PoseCheckSummary:
    checks: list[PairCheck]
    skipped: int = 0  # pairs whose frames could not be read

    def lines(self, output: Path) -> list[str]:
        counts = Counter(c.verdict for c in self.checks)
        skipped = f", {self.skipped} skipped" if self.skipped else ""
        out = [f"{len(self.checks)} pairs checked ({', '.join(f'{n} {v}' for v, n in sorted(counts.items()))}){skipped}; "
               f"report in {output}"]
        deciders = Counter(c.matcher for c in self.checks)
        if len(deciders) > 1:
            out.append("verdicts by matcher: " + ", ".join(f"{n} {m}" for m, n in deciders.most_common()))
        if counts[INCONSISTENT]:
            out.append(f"exclude the inconsistent ones with: pairs overlap ... --exclude {output}")
        return out


def check_poses(references: Dataset, queries: Dataset, pairs: Iterable[Pair], output: str | Path,
                options: PoseCheckOptions = PoseCheckOptions()) -> PoseCheckSummary:
    """The check-poses stage: every pair checked and the report written to ``output`` (write_checks); a
    pair whose frames cannot be read is logged and skipped."""
    from .data.dataset import require_distinct_names

    check_replaceable(Path(output), REPORT_FILE)  # before any matching: a file of another kind is never replaced
    require_distinct_names(references, queries)
    checker = PoseChecker(queries, references, options)
    summary = PoseCheckSummary([])
    for pair in pairs:
        try:
            summary.checks.append(checker.check(*pair))
        except DatasetError as err:
            logger.warning("skipped %s %s: %s", *pair, err)
            summary.skipped += 1
    write_checks(Path(output), summary.checks)
    return summary


HEADER = "# query reference matches agreeing share coherent verdict matcher\n"


def write_checks(path: Path, checks: Sequence[PairCheck]) -> Path:
    """One line per pair; written beside and renamed, so a kill never leaves half a report."""
    return write_text_atomic(path, HEADER + "".join(f"{c.query} {c.reference} {c.matches} {c.agreeing} {c.share:.3f} "
                                                   f"{c.coherent:.3f} {c.verdict} {c.matcher}\n" for c in checks), REPORT_FILE)


REPORT_VERDICT_COLUMN = {6: 5, 8: 6}  # report columns -> the verdict's: before the coherence column, and since


def _is_report_line(parts: list[str]) -> bool:
    verdict = REPORT_VERDICT_COLUMN.get(len(parts))
    return verdict is not None and parts[verdict] in (CONSISTENT, INCONSISTENT, UNTESTABLE)


REPORT_FILE = TextKind("a check-poses report", lambda text: columns_problem(text, _is_report_line, "a check-poses line"))


def read_flagged(path: str | Path) -> set[Pair]:
    """The pairs to exclude from a file: a check-poses report (its inconsistent pairs; reports written before
    the coherence and matcher columns have 6 columns, the verdict last) or a plain pairs file (every pair in it)."""
    path = Path(path)
    if not path.is_file():
        raise DatasetError(path, "missing file of pairs to exclude")
    flagged = set()
    for lineno, line in enumerate(path.read_text(encoding="utf-8-sig").splitlines(), 1):
        parts = line.split()
        if not parts or parts[0].startswith("#"):
            continue
        if len(parts) == 2 or (len(parts) in REPORT_VERDICT_COLUMN and parts[REPORT_VERDICT_COLUMN[len(parts)]] == INCONSISTENT):
            flagged.add((parts[0], parts[1]))
        elif len(parts) not in REPORT_VERDICT_COLUMN:
            raise DatasetError(path, f"line {lineno} is neither 'query reference' nor a check-poses line: {line!r}")
    return flagged
