"""Correspondences between a query and its references, each with a 3D point from the reference's
depth: the maps' argmax per keypoint, and local-feature matches; one lifting rule for all of them
(and for the NRE estimator's correspondences, nre.py)."""

from __future__ import annotations

import logging
from dataclasses import dataclass
from pathlib import Path
from typing import Sequence

import numpy as np

from ..data.frame import Frame
from ..errors import MissingInputError
from ..geometry import invert_pose, lift, transform_points
from ..stores.matches import read_matches

logger = logging.getLogger(__name__)


def world_points(pixels: np.ndarray, depth: np.ndarray, frame: Frame) -> np.ndarray:
    """(N, 3) world points of ``frame``'s ``pixels`` (N, 2) at ``depth`` (N,) metres."""
    return transform_points(invert_pose(frame.cam_from_world), lift(pixels.astype(np.float64), depth.astype(np.float64), frame.K))


def map_argmax(pm) -> np.ndarray:
    """(N,) each keypoint's best stored cell (the store keeps them best first), -1 where its map has none: no
    stored cell, or two or more stored cells all alike. The second is a keypoint the head pruned (``match --prune-below``): its
    map is uniform over the image, and the cell the top-k's tie-breaking put first is the same for every such
    keypoint of the pair, so LO-RANSAC would fit one degenerate pose to all of them (on the HoloLens half, 1,447 of
    a pair's 1,804 keypoints on one cell, poses millions of metres away)."""
    return np.array([idx[0] if len(idx) == 1 or (len(idx) and nll[-1] > nll[0]) else -1
                     for idx, nll in zip(pm.cells_index, pm.cells_nll)], dtype=np.int64)


def argmax_correspondences(pair_maps: Sequence, references: Sequence[Frame]) -> tuple[np.ndarray, np.ndarray]:
    """NeurHal + LO-RANSAC: each keypoint's map argmax (map_argmax), back in query pixels, with its 3D point."""
    pts2d, pts3d = [], []
    for pm, ref in zip(pair_maps, references):
        W = pm.plane_size[0]
        best = map_argmax(pm)
        has = best >= 0
        cells = np.stack([best % W, best // W], 1).astype(np.float64)
        K_C_inv = np.linalg.inv(pm.K_C)
        pix = cells @ K_C_inv[:2, :2].T + K_C_inv[:2, 2]
        X = world_points(pm.keypoints, pm.depth, ref)
        pts2d.append(pix[has])
        pts3d.append(X[has])
    return np.concatenate(pts2d), np.concatenate(pts3d)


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


@dataclass
class MatchedPoints:
    """A query's local-feature matches over its references, lifted with the references' depth."""

    pixels: np.ndarray  # (K, 2) query pixels of the matches whose reference keypoint has depth
    points3d: np.ndarray  # (K, 3) world
    references: list[str]  # references with a stored match list
    without_depth: int  # matches dropped: no depth at the reference keypoint


def matched_points(matches: Path, features: Path, q: str, refs: Sequence[str], ref_frames: Sequence[Frame]) -> MatchedPoints:
    """Query ``q``'s matches with each reference in the store ``matches`` (+ ``features``), lifted with the
    references' depth; a reference without a match list is left out of ``references``. Matches that do not fit
    their features raise (a DatasetError naming both files): the query fails with that reason, not "later"."""
    pts2d, pts3d, used, without_depth = [np.zeros((0, 2))], [np.zeros((0, 3))], [], 0
    for r, ref in zip(refs, ref_frames):
        try:
            kq, kr, _ = read_matches(matches, features, q, r)
        except MissingInputError as err:
            logger.debug("%s", err)
            continue
        used.append(r)
        if not len(kr):
            continue
        d = sample_depth(ref.load_depth(), kr)
        has_depth = np.isfinite(d) & (d > 0)
        without_depth += int((~has_depth).sum())
        X = world_points(kr[has_depth], d[has_depth], ref)
        pts2d.append(kq[has_depth].astype(np.float64))
        pts3d.append(X)
    return MatchedPoints(np.concatenate(pts2d), np.concatenate(pts3d), used, without_depth)
