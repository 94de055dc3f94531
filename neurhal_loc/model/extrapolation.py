"""A pair's trusted correspondences carried to every keypoint: the evidence gate's prior (not in the paper).

The evidence gate (neurhal.py, ``evidence_calibration = "mixture"``) mixes each keypoint's map with the
uniform map by how far the trunk's evidence trusts its peak, so a keypoint out of the query's view got
the uniform map and the maps outpainted nothing. With ``extrapolation = "homography"`` the uniform part
is replaced by a prior fitted to the pair: a homography (MAGSAC, OpenCV) from the trusted keypoints
(gate above ``extrapolation_trust``) to their maps' peaks carries every keypoint to where the pair's
dominant motion puts it, and the prior is a Gaussian of ``sigma`` cells there, mixed with a share ``floor`` of the uniform
map so that a wrong fit costs at most ln(1 / floor) nats above uniform per keypoint. A homography is
exact for a rotating camera and for a plane, and only roughly right for a translating camera in a deep
room: the Gaussian's width absorbs that. ``"epipolar"`` puts the prior on the keypoint's epipolar line
(a fitted fundamental matrix), right at any depth. A pair with too few consistent trusted peaks, or a
keypoint sent off the plane or to infinity, keeps the uniform map.

The fit sees only the maps and the gate, never the reference depth or poses, so the prior adds no
information the pose estimator lacks; it states where the maps' own trusted peaks put the rest.

Measured on the shipped weights (model card, "Stage 6 with an extrapolation prior"): on the HoloLens
validation half it takes the outpainted keypoints' mean NRE from 8.79 to 6.66 (uniform 8.96) at sigma 3,
and NRE's poses from 85.7 / 75.8% to 79.1 / 49.5% right at (1.5 m, 20 deg) / (0.25 m, 5 deg): the many
prior terms pull the pose towards one that explains a homography, which a translating camera in a deep
room is not. Wider priors (sigma 8, 12), priors for the outpainted keypoints alone and the epipolar band
(whose fits from whole cells of the 1/8 plane are 1-9 cells off) hurt less, never nothing. Off by
default; kept so that the card's figures can be made again.
"""

from __future__ import annotations

import math

import cv2
import numpy as np
import torch

from .plane import MapPlane, cell_xy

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
                  trust: float = 0.5, subcell: bool = False) -> tuple[np.ndarray, np.ndarray]:
    """One pair's trusted keypoints (n, 2) source pixels and their maps' peaks (n, 2) plane cells, float64:
    ``keypoints`` (N, 2), ``log_maps`` (N, cells) the maps before the gate's mixture, ``gates`` (N,) its
    logits; trusted: the gate's v above ``trust``. With ``subcell`` each peak is the mean of the map over its
    3x3 cells (a whole cell of the 1/8 plane is 8 network pixels)."""
    trusted = (gates > math.log(trust / (1 - trust))).cpu()
    maps = log_maps[trusted]
    peak = maps.argmax(-1)
    peak_cells = cell_xy(peak, plane_width)
    if subcell and len(peak):
        plane_height = maps.shape[-1] // plane_width
        offsets = torch.tensor([(dx, dy) for dy in (-1, 0, 1) for dx in (-1, 0, 1)], device=maps.device, dtype=torch.float32)
        neighbours = (peak_cells[:, None] + offsets).round().long()
        inside = ((neighbours[..., 0] >= 0) & (neighbours[..., 0] < plane_width) & (neighbours[..., 1] >= 0)
                  & (neighbours[..., 1] < plane_height))
        flat = (neighbours[..., 1].clamp(0, plane_height - 1) * plane_width + neighbours[..., 0].clamp(0, plane_width - 1))
        weights = torch.where(inside, maps.gather(1, flat).float().exp(), 0.0)
        peak_cells = peak_cells + (weights[..., None] * offsets).sum(1) / weights.sum(1, keepdim=True)
    return keypoints[trusted].cpu().double().numpy(), peak_cells.cpu().double().numpy()


def fit_fundamental(source_xy: np.ndarray, target_cells: np.ndarray) -> np.ndarray | None:
    """The fundamental matrix (3, 3) with target_cells^T F source = 0, robust to outliers (_robust_fit)."""
    return _robust_fit(lambda s, t: cv2.findFundamentalMat(s, t, cv2.USAC_MAGSAC, FIT_THRESHOLD_CELLS, 0.999),
                       source_xy, target_cells)


def _plane_grid(plane: MapPlane, device) -> torch.Tensor:
    """(cells, 2) float32 (x, y) of every plane cell, row-major."""
    W, Hp = plane.size
    return cell_xy(torch.arange(W * Hp, device=device), W)


def _homogeneous(keypoints: torch.Tensor) -> torch.Tensor:
    """(N, 3) float64 [x, y, 1] of keypoints (N, 2)."""
    return torch.cat([keypoints.double(), torch.ones(len(keypoints), 1, dtype=torch.float64, device=keypoints.device)], 1)


def epipolar_log_prior(keypoints: torch.Tensor, F: np.ndarray | None, H: np.ndarray | None, plane: MapPlane,
                       sigma: float, along_sigma: float, floor: float) -> torch.Tensor:
    """The epipolar prior's log-probabilities (N, cells) over ``plane`` for keypoints (N, 2) source pixels:
    (1 - floor) of a band of ``sigma`` cells about the keypoint's epipolar line F x, times a Gaussian of
    ``along_sigma`` cells about H(x) that says where along the line (none without H or with along_sigma 0),
    normalised over the plane, plus floor of the uniform map; the uniform map without F or where the line
    misses the plane. Unlike the homography's point, the line holds the truth for any depth: a pose that
    agrees with the pair's epipolar geometry pays nothing for it."""
    W, Hp = plane.size
    n, log_uniform = keypoints.shape[0], -math.log(W * Hp)
    uniform = torch.full((n, W * Hp), log_uniform, device=keypoints.device)
    if F is None:
        return uniform
    homogeneous = _homogeneous(keypoints)
    lines = homogeneous @ torch.from_numpy(F).to(keypoints.device).T  # (N, 3): a x + b y + c = 0
    norm = lines[:, :2].norm(dim=1, keepdim=True)
    grid = _plane_grid(plane, keypoints.device).double()
    distance = (grid @ lines[:, :2].T + lines[:, 2]).T / norm.clamp_min(1e-12)  # (N, cells), signed
    logits = (-0.5 / sigma**2) * distance.float() ** 2
    if H is not None and along_sigma > 0:
        carried = homogeneous @ torch.from_numpy(H).to(keypoints.device).T
        w = carried[:, 2:]
        centre = (carried[:, :2] / torch.where(w.abs() > 1e-9, w, torch.ones_like(w))).float()
        near = (w[:, 0].abs() > 1e-9)[:, None]
        logits = logits + torch.where(near, (-0.5 / along_sigma**2) * torch.cdist(centre, grid.float()) ** 2, 0.0)
    band = torch.log_softmax(logits, -1)
    prior = torch.logaddexp(band + math.log1p(-floor), torch.tensor(math.log(floor) + log_uniform))
    crosses = (norm[:, 0] > 1e-12) & (distance.abs().min(-1).values <= 1.0)  # the line passes through the plane
    return torch.where(crosses[:, None], prior, uniform)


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
