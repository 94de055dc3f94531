"""Hard negatives for the pose contrast (model/loss.py pose_contrast_loss): the pose that localize's NRE estimator
finds from a training pair's own maps, where it is wrong.

Random moves of the truth's cells were easy negatives: the contrast over them was above 0.05 nats on a quarter
of the steps (docs/model-history.md, "Stage 10 with a pose contrast"). The wrong poses that matter are the ones
the estimator picks, and on the choice scene every one of them cost NRE less than the truth. So each training
pair's maps go through what localize does with them (kept cells as the store keeps them, the shared prior divided
out, the hallucination weight, P3P-MSAC and GNC), and a pose that puts the keypoints away from the truth's cells is
the pair's negative.
"""

from __future__ import annotations

import numpy as np
import torch

from ..model.loss import pose_contrast_loss
from ..model.plane import MapPlane
from ..pose.nre import CONFIDENT_PEAK_NATS, NREEstimator, correspondences_of, project_cells
from ..pose.shared_prior import divide_shared_prior
from ..stores.maps import PairMaps, sparsify

# As match writes the maps (MatchOptions.max_cells) and localize weighs them with the shipped weights
# (localize_defaults' hallucination_weight): the negatives are the poses localize would give.
STORE_MAX_CELLS = 256
SHIPPED_HALLUCINATION_WEIGHT = 0.1
# A pose is a negative when it puts the pair's keypoints a median of this many cells or more from the truth's:
# below, it is the truth within the maps' resolution.
MIN_MEDIAN_MOVE_CELLS = 2.0


def training_estimator(seed: int = 0) -> NREEstimator:
    """The estimator localize runs with the shipped weights' settings."""
    return NREEstimator(seed=seed, hallucination_weight=SHIPPED_HALLUCINATION_WEIGHT)


def estimator_negatives(log_maps: torch.Tensor, batch: dict, plane: MapPlane, estimator: NREEstimator
                        ) -> torch.Tensor:
    """(B, N, 2) cells where the estimator's pose from each pair's maps ``log_maps`` (B, N, H, W) puts its keypoints,
    NaN for a keypoint behind that pose's camera and for every keypoint of a pair with no negative: a pair without
    3D points (a homography pair), whose estimator found no pose, or found the truth (MIN_MEDIAN_MOVE_CELLS)."""
    B, N = batch["cells"].shape[:2]
    negatives = torch.full((B, N, 2), float("nan"))
    log_omega = float(np.log(plane.cells + 1))
    nll = (-log_maps.detach().float()).cpu().numpy()
    for b in range(B):
        valid = batch["valid"][b].cpu().numpy()
        X = batch["points3d"][b].cpu().numpy().astype(np.float64)[valid]
        K = batch["target_K"][b].cpu().numpy().astype(np.float64)
        if len(X) < 4 or not (np.isfinite(X).all() and np.isfinite(K).all()):
            continue
        cells = project_pair(nll[b][valid], X, K, plane, log_omega, estimator)
        if cells is None:
            continue
        truth = batch["cells"][b].cpu().numpy()[valid]
        moved = np.linalg.norm(cells - truth, axis=1)
        moved = moved[np.isfinite(moved)]
        if len(moved) and np.median(moved) >= MIN_MEDIAN_MOVE_CELLS:
            negatives[b, torch.from_numpy(np.flatnonzero(valid))] = torch.from_numpy(cells).float()
    return negatives


def project_pair(nll: np.ndarray, points3d: np.ndarray, K_target: np.ndarray, plane: MapPlane, log_omega: float,
                 estimator: NREEstimator) -> np.ndarray | None:
    """Cells (N, 2) of the keypoints under the estimator's pose from one pair's NLL maps (N, H, W), as localize
    would pose it (NaN behind the camera), or None where it finds no pose."""
    index, values = sparsify(nll, log_omega, STORE_MAX_CELLS)
    step = log_omega / 255  # the store's quantisation, read back as localize reads it
    pair = PairMaps("", "", "", np.zeros((len(nll), 2), np.float32), points3d[:, 2].astype(np.float32), plane.K_C,
                    plane.size, log_omega, index, [v.astype(np.float32) * step for v in values])
    c = correspondences_of([divide_shared_prior(pair, plane.image_size)], [points3d], K_target)
    pose = estimator.estimate(c).cam_from_world
    if pose is None:
        return None
    cells, z = project_cells(pose[:3, :3], pose[:3, 3], c.points3d, c.Kp)
    cells[~(z > 1e-4)] = np.nan
    return cells


def hard_pose_contrast(log_maps: torch.Tensor, batch: dict, plane: MapPlane, temperature: float
                       ) -> tuple[torch.Tensor, dict]:
    """The pose contrast of a training batch against the estimator's wrong poses (estimator_negatives), each
    keypoint weighed as the estimator weighs it: (loss, the training log's figures)."""
    negatives = estimator_negatives(log_maps, batch, plane, training_estimator()).to(log_maps.device)
    peaked = -log_maps.detach().float().flatten(2).amax(-1) <= CONFIDENT_PEAK_NATS
    weights = torch.where(peaked, 1.0, SHIPPED_HALLUCINATION_WEIGHT)
    loss, contrasted = pose_contrast_loss(log_maps.float(), batch["cells"], negatives, batch["valid"], weights,
                                          temperature)
    return loss, {"pose_contrast_loss": round(loss.item(), 4), "contrasted": contrasted}
