"""auto: the matches' LO-RANSAC pose when it is confident, else NRE over the maps and the matches."""

from __future__ import annotations

from ..stores.results import pose_vector
from .base import Outcome
from .nre import NeuralReprojectionEstimator


class AutoEstimator(NeuralReprojectionEstimator):
    name = "auto"
    needs = "matches"
    reads = NeuralReprojectionEstimator.reads | {"auto_min_inliers", "auto_min_inlier_ratio", "auto_joint_refinement"}
    # with matches, always: the argmax agreement never runs (NRE over maps alone only)
    reported = tuple(s for s in NeuralReprojectionEstimator.reported if s != "argmax_agreement") + \
        ("auto_min_inliers", "auto_min_inlier_ratio")

    def pose(self, corr, ransac, pair_maps: list, frames: list, query, details: dict) -> Outcome:
        o = self.options
        confident = ransac is not None and ransac.cam_from_world is not None and \
            ransac.inliers >= o.auto_min_inliers and ransac.inliers >= o.auto_min_inlier_ratio * ransac.correspondences
        inliers = 0 if ransac is None else ransac.inliers
        share = inliers / max(ransac.correspondences, 1) if ransac is not None else 0.0
        details.update(path="matches" if confident else "nre",
                       path_reason=f"{inliers} match inliers, share {share:.2f} "
                                   f"({'>=' if confident else 'below'} {o.auto_min_inliers} and {o.auto_min_inlier_ratio:g})")
        if confident:
            return self.confident_matches_pose(ransac, corr, details, o.auto_joint_refinement)
        return super().pose(corr, ransac, pair_maps, frames, query, details)

    def on_rejected(self, result, reason: str, corr, ransac, details: dict) -> Outcome:
        if ransac is None or ransac.cam_from_world is None:
            return super().on_rejected(result, reason, corr, ransac, details)
        # the matches' pose passed LO-RANSAC's own test (its minimum inliers): auto never gives less than the matcher
        details.update(path="matches", path_reason=f"{details['path_reason']}; NRE over both: {reason}; LO-RANSAC's "
                       f"{ransac.inliers} inliers pass its minimum {self.options.ransac_min_inliers}",
                       rejected_pose=[round(v, 8) for v in pose_vector(result.cam_from_world)])
        return self.confident_matches_pose(ransac, corr, details, joint_refinement=False)

    def confident_matches_pose(self, ransac, corr, details: dict, joint_refinement: bool) -> Outcome:
        """The matches' LO-RANSAC pose, accepted without the support test. With ``joint_refinement`` it is refined
        jointly with the maps at the finest scale, the refinement kept only where the matches fit it no worse
        (where the matches leave a direction loose, few of them in one corner of a low-overlap view, the maps
        would pull the pose along it)."""
        pose = ransac.cam_from_world
        score = self.nre.evaluate(corr, pose)
        refinement = "off"
        if joint_refinement:
            refined = self.nre.refine(corr, pose, sigmas=self.nre.sigmas[-1:])
            at_refined = self.nre.evaluate(corr, refined)
            refinement = "kept" if at_refined.match_cost <= score.match_cost else "dropped"
            if refinement == "kept":
                pose, score = refined, at_refined
        details.update(inliers=ransac.inliers, correspondences=ransac.correspondences,
                       inlier_ratio=round(ransac.inliers / max(ransac.correspondences, 1), 4), joint_refinement=refinement,
                       cost=score.cost, support=score.support, keypoints=len(corr.points3d),
                       match_support=score.match_support, matches=corr.match_count,
                       support_fraction=round(score.support / max(len(corr.points3d), 1), 4), start="matches-lo-ransac")
        details.pop("timings", None)  # those of the NRE run whose pose this is not, if any
        return pose, {**details, "status": "ok"}
