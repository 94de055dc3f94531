"""Outpainting from the maps themselves: where a pair's confident maps say the rest of the keypoints land.

NeurHal's maps are v * map + (1 - v) * uniform (the lighterglue head's visibility v, or the evidence gate's):
a keypoint the network does not see in the query image gets the uniform map, so out-of-view keypoints sit
at ln|Omega| and the maps outpaint nothing (model card, every stage). This module adds, after the network,
what its own confident keypoints imply: a homography fitted (MAGSAC, OpenCV) from the
keypoints whose visibility is above ``trust`` to their maps' peaks carries every keypoint to where the
pair's dominant motion puts it, and the uniform part of each map, (1 - v) of it, is replaced by the prior
there (a Gaussian of ``sigma`` cells plus ``floor`` of the uniform map):

    outpainted(x) = map(x) + (1 - v) * (prior(x) - uniform(x))

It works on any maps of that form, the network's dense maps or the stored truncated ones (whose cells at
ln|Omega| read as uniform), and it needs no weights, since v is read off the map: the mass a map holds
above the uniform level, less the uniform share of those cells, is v's share (exact for the network's
maps up to the small in-image mass below uniform).

Why the pose estimator does not read these maps: the prior is a function of the same maps' peaks, so it
adds no information about the pose, and read by NRE it pulls the pose towards one that explains a
homography, which a translating camera in a room is not: with the shipped weights, NRE over the outpainted
maps poses 89.0 / 73.6% of the HoloLens validation half right at (1.5 m, 20 deg) / (0.25 m, 5 deg) against
90.1 / 80.2% over the stored ones (model card, "Outpainting from the maps' own motion"). It serves what
outpainting is for besides the pose: saying where an out-of-view point lies (``evaluate --maps`` and
``model validate`` score it, as the paper's Fig. 3).
"""

from __future__ import annotations

import math

import cv2
import numpy as np
import torch

from .plane import MapPlane, cell_xy, store_plane

# The prior's width, uniform floor and the visibility a keypoint needs to take part in the fit, chosen on 60
# pairs of the HoloLens walk's first half (sigma 2-6 cells gave outpainted NRE 6.53-6.88 there, floor 0.05-0.3
# moved it by under 0.15; docs/model-history.md).
OUTPAINTING_SIGMA_CELLS = 3.0
OUTPAINTING_FLOOR = 0.1
OUTPAINTING_TRUST = 0.5
# MAGSAC's inlier threshold, in plane cells (a peak within it agrees with the fit)
FIT_THRESHOLD_CELLS = 1.5
# below this many agreeing trusted peaks a pair's fit is not believed
MIN_FIT_INLIERS = 8


def _robust_fit(estimate, source_xy: np.ndarray, target_cells: np.ndarray) -> np.ndarray | None:
    """A (3, 3) model from OpenCV's ``estimate`` (MAGSAC, FIT_THRESHOLD_CELLS) of source points (n, 2) to
    plane cells (n, 2), or None when fewer than MIN_FIT_INLIERS points agree with it."""
    if len(source_xy) < MIN_FIT_INLIERS:
        return None
    try:
        model, inliers = estimate(source_xy.astype(np.float64), target_cells.astype(np.float64))
    except cv2.error:  # USAC asserts on some degenerate samples (3 of 91 HoloLens pairs): no fit
        return None
    if model is None or model.shape != (3, 3) or inliers is None or int(inliers.sum()) < MIN_FIT_INLIERS:
        return None
    return model


def fit_homography(source_xy: np.ndarray, target_cells: np.ndarray) -> np.ndarray | None:
    """The homography (3, 3) from source points (n, 2) to plane cells (n, 2), robust to outliers (_robust_fit)."""
    return _robust_fit(lambda s, t: cv2.findHomography(s, t, cv2.USAC_MAGSAC, FIT_THRESHOLD_CELLS), source_xy, target_cells)


def trusted_peaks(keypoints: torch.Tensor, log_maps: torch.Tensor, gates: torch.Tensor, plane_width: int,
                  trust: float = 0.5) -> tuple[np.ndarray, np.ndarray]:
    """One pair's trusted keypoints (n, 2) source pixels and their maps' peaks (n, 2) plane cells, float64:
    ``keypoints`` (N, 2), ``log_maps`` (N, cells), ``gates`` (N,) the logits of their visibility; trusted: v
    above ``trust``."""
    trusted = (gates > math.log(trust / (1 - trust))).cpu()
    peak_cells = cell_xy(log_maps[trusted].argmax(-1), plane_width)
    return keypoints[trusted].cpu().double().numpy(), peak_cells.cpu().double().numpy()


def _plane_grid(plane: MapPlane, device) -> torch.Tensor:
    """(cells, 2) float32 (x, y) of every plane cell, row-major."""
    W, Hp = plane.size
    return cell_xy(torch.arange(W * Hp, device=device), W)


def _homogeneous(keypoints: torch.Tensor) -> torch.Tensor:
    """(N, 3) float64 [x, y, 1] of keypoints (N, 2)."""
    return torch.cat([keypoints.double(), torch.ones(len(keypoints), 1, dtype=torch.float64, device=keypoints.device)], 1)


def homography_log_prior(keypoints: torch.Tensor, H: np.ndarray | None, plane: MapPlane, sigma: float,
                         floor: float, outside_only: bool = False) -> torch.Tensor:
    """The prior's log-probabilities (N, cells) over ``plane`` for keypoints (N, 2) source pixels: (1 - floor)
    of a Gaussian of ``sigma`` cells at H(x), normalised over the plane, plus floor of the uniform map; the
    uniform map where H is None or sends the keypoint off the plane, and with ``outside_only`` where it
    sends it into the query image (only the keypoints the fit outpaints get a prior)."""
    W, Hp = plane.size
    log_uniform = -math.log(W * Hp)
    n = keypoints.shape[0]
    if H is None:
        return torch.full((n, W * Hp), log_uniform, device=keypoints.device)
    projected = _homogeneous(keypoints) @ torch.from_numpy(H).to(keypoints.device).T
    w = projected[:, 2:]
    centre = (projected[:, :2] / w).float()
    on_plane = (w[:, 0] > 1e-9) & plane.contains(centre)
    if outside_only:
        (px, py), (fw, fh) = plane.pad, plane.feature_size
        in_image = (centre[:, 0] > px - 0.5) & (centre[:, 0] < px + fw - 0.5) & (centre[:, 1] > py - 0.5) & (centre[:, 1] < py + fh - 0.5)
        on_plane = on_plane & ~in_image
    centre = torch.where(on_plane[:, None], centre, torch.zeros_like(centre))
    gaussian = torch.log_softmax((-0.5 / sigma**2) * torch.cdist(centre, _plane_grid(plane, keypoints.device)) ** 2, -1)
    prior = torch.logaddexp(gaussian + math.log1p(-floor), torch.tensor(math.log(floor) + log_uniform))
    return torch.where(on_plane[:, None], prior, torch.tensor(log_uniform, device=keypoints.device))


def map_visibility(log_maps: torch.Tensor) -> torch.Tensor:
    """(N,) estimated v of maps v * map + (1 - v) * uniform, log-probabilities (N, cells): the mass above
    the uniform level, less the uniform share of the cells that hold it, over what is left of one."""
    p = log_maps.float().exp()
    uniform = 1.0 / log_maps.shape[-1]
    above = p > uniform * (1 + 1e-3)  # a stored map's truncated cells read ln(cells + 1): not above
    count = above.sum(-1).float()
    mass = (p * above).sum(-1)
    return ((mass - uniform * count) / (1 - uniform * count).clamp_min(1e-6)).clamp(0.0, 1.0)


def outpainted_log_maps(log_maps: torch.Tensor, keypoints: torch.Tensor, plane: MapPlane,
                        sigma: float = OUTPAINTING_SIGMA_CELLS, floor: float = OUTPAINTING_FLOOR,
                        trust: float = OUTPAINTING_TRUST, usable: torch.Tensor | None = None
                        ) -> tuple[torch.Tensor, np.ndarray | None]:
    """One pair's maps (N, H, W) log-probabilities over ``plane`` with their uniform part replaced by the
    homography prior (module docstring), and the homography; the maps unchanged and None where no fit is
    believed. ``keypoints`` (N, 2) in any source-image pixels (the fit absorbs the scale); only the ``usable``
    ones (N,) bool, where given, take part in the fit."""
    flat = log_maps.reshape(len(log_maps), -1).float()
    if flat.shape[-1] != plane.cells:
        raise ValueError(f"maps of {flat.shape[-1]} cells do not lie on a plane of {plane.cells}")
    visibility = map_visibility(flat)
    gates = torch.logit(visibility)  # trusted_peaks takes the gate's logits
    if usable is not None:
        gates = gates.masked_fill(~usable.to(gates.device), -torch.inf)
    H = fit_homography(*trusted_peaks(keypoints, flat, gates, plane.size[0], trust))
    if H is None:
        return log_maps, None
    prior = homography_log_prior(keypoints.to(flat.device), H, plane, sigma, floor).exp()
    uniform = 1.0 / flat.shape[-1]
    p = flat.exp() + (1 - visibility)[:, None] * (prior - uniform)
    # never below the mixture's own floor: an underestimated v must not make a cell impossible
    p = torch.maximum(p, (1 - visibility)[:, None] * floor * uniform).clamp_min(1e-30)
    return p.log().reshape(log_maps.shape), H


def outpainted_nll(pair, store_attrs: dict) -> tuple[np.ndarray, np.ndarray | None]:
    """A stored pair's maps outpainted: (N, H, W) float32 NLL over the plane, and the homography (None where
    no fit is believed and the maps are the stored ones). ``pair`` is a ``MapsReader.read`` result,
    ``store_attrs`` that reader's ``attrs``."""
    plane = store_plane(store_attrs)
    log_maps, H = outpainted_log_maps(torch.from_numpy(-pair.dense_nll()), torch.from_numpy(np.asarray(pair.keypoints, np.float32)), plane)
    return (-log_maps).numpy(), H
