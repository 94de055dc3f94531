"""What an estimator is given for one query, what it returns, and the outcomes every estimator shares."""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from ..errors import MissingInputError, UsageError
from ..stores.results import pose_vector

if TYPE_CHECKING:
    from ..data.frame import Frame
    from ..localization import LocalizeOptions
    from ..pose.correspondences import MatchedPoints
    from ..stores.maps import MapsReader, PairMaps

Outcome = tuple["np.ndarray | None", dict]  # (cam_from_world 3x4 or None, the query's record)


@dataclass
class QueryInputs:
    """One query as the localize stage hands it to an estimator: its frame, its references (in the pairs' order)
    and the stores the user gave (maps and/or matches), read only when the estimator asks."""

    name: str
    frame: "Frame"
    references: list[str]
    reference_frames: list["Frame"]
    maps: "MapsReader | None"
    options: "LocalizeOptions"

    def pair_maps(self) -> tuple[list["PairMaps"], list["Frame"], list[str]]:
        """(maps, reference frames, reference names) of the pairs whose maps are stored; none without --maps. Given
        maps and none stored for this query yet, a MissingInputError: a later run tries the query again."""
        if self.maps is None:
            return [], [], []
        available = [(r, f) for r, f in zip(self.references, self.reference_frames) if (self.name, r) in self.maps]
        if not available:
            raise MissingInputError(self.maps.path, f"has no maps for query {self.name} yet (run match first; a rerun "
                                    "tries it again)")
        return self.maps.read_batch([(self.name, r) for r, _ in available]), [f for _, f in available], \
            [r for r, _ in available]

    def matched(self) -> "MatchedPoints | None":
        """The matches of the query's pairs with reference depth (None without --matches); given matches and none
        stored for this query yet, a MissingInputError."""
        if self.options.matches is None:
            return None
        from ..pose.correspondences import matched_points

        matched = matched_points(self.options.matches, self.options.features, self.name, self.references,
                                 self.reference_frames)
        if not matched.references:
            raise MissingInputError(self.options.matches, f"has no matches for query {self.name} yet (a rerun tries it "
                                    "again)")
        return matched


class Estimator:
    """A pose estimator: built once per worker from the stage's options (it must pickle, for Ray), then
    ``estimate`` once per query. Subclasses say what they take in ``uses_maps`` / ``uses_matches`` / ``needs``."""

    name = ""
    # The LocalizeOptions fields of an estimator's own that its poses depend on: a results file records only these
    # (besides the stores, the seed and the fallback), so that resuming it is never refused over a setting that cannot
    # change its poses. None: every field (the safe default of an estimator that does not say).
    reads: frozenset[str] | None = None
    # Those of them that a report names beside the method: the thresholds that decide which poses are given.
    reported: tuple[str, ...] = ()
    uses_maps = True  # takes --maps
    uses_matches = True  # takes --matches
    needs = "maps or matches"  # "maps or matches", "matches", "maps xor matches" or "nothing"

    def __init__(self, options: "LocalizeOptions"):
        self.options = options

    @classmethod
    def check_options(cls, options: "LocalizeOptions") -> None:
        """A UsageError, before any data is read, where the options give this estimator what it cannot use or
        not what it needs."""
        maps, matches = options.maps is not None, options.matches is not None
        if matches and not cls.uses_matches:
            raise UsageError(f"the {cls.name} estimator uses no matches (--matches)")
        if maps and not cls.uses_maps:
            raise UsageError(f"the {cls.name} estimator uses no maps (--maps)")
        if cls.needs == "maps xor matches" and maps and matches:
            raise UsageError(f"{cls.name} takes --maps or --matches, not both: NRE and auto use both")
        if cls.needs == "matches" and not matches and (maps or not cls.uses_maps):
            raise UsageError(f"estimator {cls.name} needs --matches" + (" (with --maps, or alone)" if cls.uses_maps else ""))
        if cls.needs != "nothing" and not (maps or matches):
            raise UsageError(f"estimator {cls.name} needs --maps or --matches (or both)")

    def estimate(self, inputs: QueryInputs) -> Outcome:
        """The query's pose (None if it fails) and its record: "status" ("ok" or "failed"), a "reason" when it
        failed, and whatever else says how the pose was found."""
        raise NotImplementedError


def rejected(details: dict, reason: str, cam_from_world: np.ndarray) -> Outcome:
    """A pose too weakly supported: a failure whose record keeps the pose, so that a looser threshold
    needs no rerun."""
    return None, {**details, "status": "failed", "reason": reason,
                  "rejected_pose": [round(v, 8) for v in pose_vector(cam_from_world)]}


def ransac_outcome(result, details: dict, min_inlier_ratio: float) -> Outcome:
    """The pose and record of a LO-RANSAC run; too small a share of inliers is a failure, its pose kept
    in the record."""
    ratio = result.inliers / max(result.correspondences, 1)
    details = {**details, "inliers": result.inliers, "correspondences": result.correspondences,
               "inlier_ratio": round(ratio, 4)}
    if result.cam_from_world is None:
        return None, {**details, "status": "failed", "reason": result.status}
    if ratio < min_inlier_ratio:
        return rejected(details, f"low inlier share ({ratio:.3f} < {min_inlier_ratio:g})", result.cam_from_world)
    return result.cam_from_world, {**details, "status": "ok"}
