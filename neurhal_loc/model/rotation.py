"""Which quarter turn of the query image faces the reference most nearly upright (match's rotation search).

Neither XFeat's features nor LighterGlue's layers are rotation invariant: on TUM fr1/rpy (a handheld camera
rolled on purpose) NeurHal+NRE poses 91% of the pairs whose relative roll is under 45 degrees and 21% of those
over 60 (XFeat 95-96% and 17%; SIFT, rotation invariant, 83% and 83%). Turning the query by the quarter turn
that undoes most of the roll brings such a pair back under 45 degrees.

The turn is chosen from the trunk's 1/8 features alone (cheap next to the head): for each turn, the confident
mutual nearest neighbours between the reference's cells (lifted to 3D by its depth) and the turned query's
cells, and how many of them one camera pose explains (P3P RANSAC). Counting the mutual neighbours alone is
not enough under 20% overlap: there a hundred or so chance neighbours outnumber the true ones at every turn,
while a pose explains only the true ones.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Hashable

import cv2
import numpy as np
import torch
import torch.nn.functional as F

from .plane import cell_centres
from .trunk_cache import TrunkCache

# A mutual nearest neighbour counts when its cosine is above this: XFeat's 1/8 features of matching cells
# lie around 0.9, while at a wrong turn most mutual pairs are chance ones, under 0.8.
CONFIDENT_COSINE = 0.8
# A turn is taken only when a pose explains this many times the untouched query's count, and at least
# MIN_TURN_INLIERS: near 45 degrees of roll two turns score alike, and a scene without roll must never
# pay for a chance lead.
TURN_MARGIN = 1.5
MIN_TURN_INLIERS = 30
RANSAC_ITERATIONS = 300
# The search runs on images of at most this height (the size its counts were set at): at 640x480 its cosines
# over 4,800 cells took 0.6-0.7 s a pair (profiled beside another job), more than the trunk; at 288 px, 0.07 s.
SEARCH_HEIGHT = 288


@dataclass
class TurnFeatures:
    """The trunk's features (1, C, h, w) of the source and of the target turned k = 0..3 quarter turns: the
    search reads them, and the head reuses the source's and the chosen turn's."""

    source: torch.Tensor
    turned: list[torch.Tensor]


def turn_features(model, source: torch.Tensor, target: torch.Tensor, cache: TrunkCache | None = None,
                  keys: tuple[Hashable, Hashable] | None = None) -> TurnFeatures:
    """The trunk over the source and the four turns of the target, each image alone (model/trunk_cache.py), in
    float32 whatever autocast the caller runs: the search's counts were set in float32 and some pairs lie at its
    thresholds (in bfloat16 4 of 250 real HoloLens and TUM pairs turned otherwise: docs/model-history.md, "Fitted
    pruning heads, and the rotation search's precision"). With a ``cache``, ``keys`` name the two images in it."""
    if cache is None:
        cache, keys = TrunkCache(), ("source", "target")
    elif keys is None:
        raise ValueError("turn_features: a cache needs the keys that name the two images in it")
    shape = tuple(source.shape[-2:]), tuple(target.shape[-2:])
    with torch.autocast(source.device.type, enabled=False):
        s = cache.get((keys[0], shape[0], 0, "search"), lambda: model.trunk_features(source))
        turned = [cache.get((keys[1], shape[1], k, "search"),
                            lambda k=k: model.trunk_features(torch.rot90(target, k, dims=(-2, -1))))
                  for k in range(4)]
    return TurnFeatures(s, turned)


def quarter_turn_scores(model, source: torch.Tensor, target: torch.Tensor, source_depth: np.ndarray,
                        K_source: np.ndarray, K_target: np.ndarray, features: TurnFeatures | None = None) -> list[int]:
    """For k = 0..3: how many confident mutual nearest neighbours between the source's 1/8 cells and the
    cells of the target turned k quarter turns counter-clockwise (torch.rot90) one pose of the target
    camera explains within one cell. ``source`` and ``target`` are (1, 3, H, W) RGB in [0, 1] at the
    network size, ``source_depth`` (Hs, Ws) the source's depth there (NaN or 0 where unknown), ``K_source`` and
    ``K_target`` the intrinsics at that size; ``features``: turn_features of the two, if already computed."""
    stride = model.config.stride
    features = features or turn_features(model, source, target)
    source_cells, source_xy = _unit_cells(features.source, stride)
    d = source_depth[source_xy[:, 1].astype(int), source_xy[:, 0].astype(int)]
    known = np.isfinite(d) & (d > 0)
    if not known.any():  # nothing to lift to 3D: no turn can be told from another
        return [0, 0, 0, 0]
    rays = np.c_[source_xy[known], np.ones(int(known.sum()))] @ np.linalg.inv(K_source).T
    points = rays * d[known, None]
    source_cells = source_cells[:, torch.from_numpy(known).to(source_cells.device)]
    h, w = target.shape[-2] // stride, target.shape[-1] // stride
    untouched_index = torch.arange(h * w).view(h, w)
    target_xy = cell_centres(h, w, stride, "cpu")[0].numpy()
    scores = []
    for k in range(4):
        turned_cells, _ = _unit_cells(features.turned[k], stride)
        # each turned cell's index in the untouched query's grid: the pose is solved in the query's own frame
        back = torch.rot90(untouched_index, k).flatten().numpy()
        cos = source_cells.T @ turned_cells
        best, forward = cos.max(1)
        mutual = (cos.argmax(0)[forward] == torch.arange(len(forward), device=cos.device)) & (best > CONFIDENT_COSINE)
        pairs = torch.nonzero(mutual)[:, 0].cpu().numpy()
        scores.append(_pose_inliers(points[pairs], target_xy[back[forward.cpu().numpy()[pairs]]], K_target, stride))
    return scores


def upright_quarter_turns(scores: list[int]) -> int:
    """The quarter turn (0..3) to apply to the query: the best-scoring one if it beats the untouched query's
    score by TURN_MARGIN and reaches MIN_TURN_INLIERS, else 0."""
    best = max(range(4), key=lambda k: scores[k])
    return best if scores[best] > TURN_MARGIN * scores[0] and scores[best] >= MIN_TURN_INLIERS else 0


def _unit_cells(features: torch.Tensor, stride: int) -> tuple[torch.Tensor, np.ndarray]:
    """The trunk's unit feature per cell (C, cells), float32, from its features (1, C, h, w), and the cells'
    pixel centres (cells, 2)."""
    features = features[0].float()
    return F.normalize(features.flatten(1), dim=0), cell_centres(*features.shape[-2:], stride, "cpu")[0].numpy()


def _pose_inliers(points: np.ndarray, pixels: np.ndarray, K: np.ndarray, stride: int) -> int:
    """How many 3D-2D correspondences the best P3P RANSAC pose reprojects within one cell; 0 below 6."""
    if len(points) < 6:
        return 0
    cv2.setRNGSeed(0)  # the same pair gets the same turn on every run
    ok, _, _, inliers = cv2.solvePnPRansac(points.astype(np.float64), pixels.astype(np.float64), K, None,
                                           iterationsCount=RANSAC_ITERATIONS, reprojectionError=float(stride),
                                           confidence=0.999, flags=cv2.SOLVEPNP_AP3P)
    return int(len(inliers)) if ok and inliers is not None else 0
