"""NRE (pose/nre.py) over the maps, the matches, or both, with the acceptance tests that belong to the weights."""

from __future__ import annotations

import numpy as np

from ..errors import DatasetError
from ..geometry import pose_errors
from ..model.plane import MapPlane
from ..pose.correspondences import MatchedPoints
from ..pose.match_terms import MatchTerms
from ..pose.nre import DEFAULT_HALLUCINATION_WEIGHT, NREEstimator, build_correspondences, matches_only_correspondences
from ..pose.shared_prior import divide_shared_prior
from .base import Estimator, Outcome, QueryInputs, rejected
from .lo_ransac import RANSAC_SETTINGS, argmax_ransac, matches_ransac

# A query without maps (matches alone under NRE) gets the plane NeurHal would give it: cells of
# 8 query pixels, padded by half the image on each side.
MATCHES_ONLY_STRIDE, MATCHES_ONLY_GAMMA = 8, 0.5
# A pose with its supporting keypoints that fails the confident count or share is given where LO-RANSAC on the
# maps' argmax lands this close to it (metres between camera centres, degrees). On the HoloLens validation half (maps
# of every grid point) every tolerance from (0.1 m, 2 deg) to (1 m, 15 deg) gave the same poses (one more right, none
# wrong); this is the middle of that range, and one of evaluate's thresholds.
ARGMAX_AGREEMENT_M, ARGMAX_AGREEMENT_DEG = 0.5, 10.0


class NeuralReprojectionEstimator(Estimator):
    """NRE over the maps and the matches (either may be missing); a pose that fails the support tests is a
    failure whose record keeps it."""

    name = "nre"
    # LO-RANSAC's settings too: the matches' pose starts NRE, the argmax's is the agreement's
    reads = RANSAC_SETTINGS | {"p3p_iterations", "top_fraction", "min_support", "min_support_fraction",
                               "min_confident_support", "min_confident_share", "match_sigma_px", "match_outlier_share",
                               "map_weight", "hallucination_weight", "divide_shared_prior", "min_match_support",
                               "ransac_start", "argmax_agreement"}
    reported = ("min_support", "min_support_fraction", "min_confident_support", "min_confident_share", "map_weight",
                "hallucination_weight", "divide_shared_prior", "argmax_agreement")

    def __init__(self, options):
        super().__init__(options)
        weight = options.hallucination_weight
        self.nre = NREEstimator(options.p3p_iterations, options.top_fraction, seed=options.seed,
                                map_weight=options.map_weight,
                                hallucination_weight=DEFAULT_HALLUCINATION_WEIGHT if weight is None else weight)

    def estimate(self, inputs: QueryInputs) -> Outcome:
        pair_maps, frames, used = inputs.pair_maps()
        matched = inputs.matched()
        details: dict = {"references_used": used}
        if matched is not None:
            details["references_matched"] = matched.references
            details["matches_without_depth"] = matched.without_depth
        has_matches = matched is not None and len(matched.pixels) >= 4
        ransac = matches_ransac(matched, inputs.frame, self.options) if has_matches else None
        corr = self.correspondences(pair_maps, frames, matched if has_matches else None, inputs.frame)
        return self.pose(corr, ransac, pair_maps, frames, inputs.frame, details)

    def correspondences(self, pair_maps: list, frames: list, matched: MatchedPoints | None, query):
        """The NRE terms of the query: its maps' keypoints and its matches, on the maps' plane (or, with no maps,
        the plane NeurHal would give the query)."""
        if pair_maps:
            K_C, plane_size, log_omega = pair_maps[0].K_C, pair_maps[0].plane_size, float(pair_maps[0].log_omega)
        else:
            w, h = query.image_size
            s = MATCHES_ONLY_STRIDE
            plane = MapPlane((w, h), s, (int(round(MATCHES_ONLY_GAMMA * w / s)), int(round(MATCHES_ONLY_GAMMA * h / s))))
            K_C, plane_size, log_omega = plane.K_C, plane.size, float(np.log(plane.cells + 1))
        terms = self.match_terms(matched, K_C, query.K) if matched is not None else None
        if pair_maps:
            if self.options.divide_shared_prior:
                pair_maps = [divide_shared_prior(pm, query.image_size) for pm in pair_maps]
            return build_correspondences(pair_maps, frames, query.K, terms)
        if terms is not None:
            return matches_only_correspondences(terms, plane_size, log_omega)
        raise DatasetError(self.options.matches, "has no matches with reference depth for this query, and there are no maps")

    def match_terms(self, matched: MatchedPoints, K_C: np.ndarray, K_query: np.ndarray) -> MatchTerms:
        """The matches on the query's map plane (pose/match_terms.py), their noise converted to cells."""
        Kp = K_C @ K_query
        return MatchTerms(matched.points3d, np.tile([Kp[0, 0], Kp[1, 1], Kp[0, 2], Kp[1, 2]], (len(matched.points3d), 1)),
                          matched.pixels @ K_C[:2, :2].T + K_C[:2, 2], self.options.match_sigma_px * float(K_C[0, 0]),
                          self.options.match_outlier_share)

    def pose(self, corr, ransac, pair_maps: list, frames: list, query, details: dict) -> Outcome:
        """NRE from P3P starts (and the matches' LO-RANSAC pose, and with ``ransac_start`` the maps' argmax one),
        then the support tests."""
        extra = [ransac.cam_from_world] if ransac is not None and ransac.cam_from_world is not None else []
        if self.options.ransac_start and pair_maps:
            start, _ = argmax_ransac(pair_maps, frames, query, self.options)
            extra.append(start.cam_from_world)
        result = self.nre.estimate(corr, extra_starts=extra)
        nre_details(details, result)
        if result.cam_from_world is None:
            return None, {**details, "status": "failed", "reason": result.status}
        reason = self.support_failure(result)
        if reason is not None and pair_maps and not result.matches and self.options.argmax_agreement \
                and result.support >= self.needed_support(result):  # agreement stands in for the confident tests only
            reason = self.argmax_disagreement(result, reason, pair_maps, frames, query, details)
        if reason is None:
            return result.cam_from_world, {**details, "status": "ok"}
        return self.on_rejected(result, reason, corr, ransac, details)

    def on_rejected(self, result, reason: str, corr, ransac, details: dict) -> Outcome:
        return rejected(details, reason, result.cam_from_world)

    def argmax_disagreement(self, result, reason: str, pair_maps: list, frames: list, query, details: dict) -> str | None:
        """None where LO-RANSAC on the maps' argmax, passing its own inlier share, lands within (ARGMAX_AGREEMENT_M,
        ARGMAX_AGREEMENT_DEG) of NRE's pose: two estimators over the same maps, one on their peaks' consensus, one on
        the whole maps, agree. Else ``reason`` and why they do not. Asked only of poses with enough supporting
        keypoints: it stands in for the confident count and share, which fail most right poses where few maps peak."""
        argmax, _ = argmax_ransac(pair_maps, frames, query, self.options)
        share = argmax.inliers / max(argmax.correspondences, 1)
        details["timings"]["agreement_s"] = round(argmax.seconds, 4)
        if argmax.cam_from_world is None:
            return f"{reason}; LO-RANSAC on the argmax found no pose to agree ({argmax.status})"
        needed = self.options.ransac_min_inlier_ratio or 0.0
        if share < needed:
            return f"{reason}; LO-RANSAC on the argmax too weak to agree (inlier share {share:.3f} < {needed:g})"
        rotation_deg, distance_m = pose_errors(result.cam_from_world, argmax.cam_from_world)
        details["argmax_agreement"] = {"m": round(distance_m, 3), "deg": round(rotation_deg, 2),
                                       "inlier_ratio": round(share, 4)}
        if distance_m <= ARGMAX_AGREEMENT_M and rotation_deg <= ARGMAX_AGREEMENT_DEG:
            details["accepted_by"] = f"argmax agreement, after {reason}"
            return None
        return (f"{reason}; LO-RANSAC on the argmax lands {distance_m:.2f} m, {rotation_deg:.1f} deg from it "
                f"(agreement needs {ARGMAX_AGREEMENT_M:g} m, {ARGMAX_AGREEMENT_DEG:g} deg)")

    def needed_support(self, result) -> int:
        """The supporting keypoints a pose needs: a count and a share of all."""
        o = self.options
        return max(o.min_support, int(np.ceil(o.min_support_fraction * result.keypoints)))

    def support_failure(self, result) -> str | None:
        """Why NRE's pose is too weakly supported, or None where it passes. Maps alone: enough supporting keypoints
        (a count and a share of all), enough confident ones, a share of the peaked ones that agree. Maps and
        matches: each kind of evidence in units of its own threshold, their sum at least one."""
        o = self.options
        needed = self.needed_support(result)
        confident, share = o.min_confident_support or 0, o.min_confident_share or 0.0
        if not result.matches:
            if result.support < needed:
                return f"low support ({result.support} < {needed} keypoints)"
            if result.confident_support < confident:
                return f"few confident keypoints ({result.confident_support} < {confident})"
            if result.confident_share < share:
                return (f"few peaked keypoints agree ({result.peaked_agreeing} of {result.peaked}, "
                        f"{result.confident_share:.2f} < {share:g})")
            return None
        maps_share = (result.support / needed if needed else 1.0) if result.keypoints else 0.0
        if confident and result.keypoints:  # the maps' share is that of their weakest test
            maps_share = min(maps_share, result.confident_support / confident)
        if share and result.keypoints:
            maps_share = min(maps_share, result.confident_share / share)
        evidence = maps_share + result.match_support / o.min_match_support
        if evidence >= 1.0:
            return None
        tests = [f"{result.support} supporting keypoints of {needed} needed"]
        tests += [f"{result.confident_support} confident of {confident}"] if confident else []
        tests += [f"a peaked share of {result.confident_share:.2f} of {share:g}"] if share else []
        return (f"low support (maps {maps_share:.2f} of their threshold: {', '.join(tests)}; matches "
                f"{result.match_support / o.min_match_support:.2f}: {result.match_support} supporting of "
                f"{o.min_match_support}; {evidence:.2f} in all, 1 needed)")


def nre_details(details: dict, result) -> None:
    """What a record keeps of an NRE run: cost, the support counts the tests read, how it started, its times."""
    details.update(cost=result.cost, support=result.support, confident_support=result.confident_support,
                   peaked=result.peaked, confident_share=round(result.confident_share, 4),
                   keypoints=result.keypoints, start=result.start,
                   support_fraction=round(result.support / max(result.keypoints, 1), 4),
                   timings={k: round(v, 4) for k, v in result.timings.items()})
    if result.matches:
        details.update(match_support=result.match_support, matches=result.matches)
