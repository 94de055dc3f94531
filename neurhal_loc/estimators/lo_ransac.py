"""LO-RANSAC (pycolmap) on local-feature matches, or on NeurHal's maps' argmax."""

from __future__ import annotations

from ..pose.correspondences import MatchedPoints, argmax_correspondences
from ..pose.ransac import DEFAULT_MAX_ERROR_PX, estimate_pose
from .base import Estimator, Outcome, QueryInputs, ransac_outcome

ARGMAX_THRESHOLD_CELLS = 1.5  # LO-RANSAC on NeurHal's argmax: threshold in map cells
RANSAC_SETTINGS = frozenset({"ransac_max_error_px", "ransac_min_inliers", "ransac_min_inlier_ratio"})


class RansacEstimator(Estimator):
    name = "lo-ransac"
    needs = "maps xor matches"
    reads = RANSAC_SETTINGS
    reported = ("ransac_min_inliers", "ransac_min_inlier_ratio")

    def estimate(self, inputs: QueryInputs) -> Outcome:
        options = self.options
        if options.matches is not None:
            matched = inputs.matched()
            result = matches_ransac(matched, inputs.frame, options)
            details = {"references_used": matched.references, "timings": {"total_s": round(result.seconds, 4)}}
            if matched.without_depth:
                details["matches_without_depth"] = matched.without_depth
            return ransac_outcome(result, details, options.ransac_min_inlier_ratio or 0.0)
        pair_maps, frames, used = inputs.pair_maps()
        result, threshold = argmax_ransac(pair_maps, frames, inputs.frame, options)
        details = {"references_used": used, "threshold_px": round(threshold, 3),
                   "timings": {"total_s": round(result.seconds, 4)}}
        return ransac_outcome(result, details, options.ransac_min_inlier_ratio)  # resolved by with_calibrated_thresholds


def matches_ransac(matched: MatchedPoints, query, options):
    """pycolmap's LO-RANSAC on the matches' 2D-3D correspondences."""
    return estimate_pose(matched.pixels, matched.points3d, query.K, query.image_size,
                         options.ransac_max_error_px or DEFAULT_MAX_ERROR_PX, options.ransac_min_inliers, options.seed)


def argmax_ransac(pair_maps: list, frames: list, query, options):
    """NeurHal + LO-RANSAC: pycolmap on the maps' argmax; (result, threshold in query pixels)."""
    pts2d, pts3d = argmax_correspondences(pair_maps, frames)
    # an argmax is only known to a map cell: the threshold is in cells unless one is given
    cell_px = 1.0 / pair_maps[0].K_C[0, 0]
    threshold = options.ransac_max_error_px or ARGMAX_THRESHOLD_CELLS * cell_px
    return estimate_pose(pts2d, pts3d, query.K, query.image_size, threshold, options.ransac_min_inliers, options.seed), threshold
