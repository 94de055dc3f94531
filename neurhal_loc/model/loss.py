"""The NRE loss of the paper's eq. (2), and the per-keypoint map read-outs it rests on."""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F

from ..covisibility import Label
from .plane import cell_xy


def read_log_maps(log_maps: torch.Tensor, cells: torch.Tensor) -> torch.Tensor:
    """Bilinear interpolation of log maps (B, N, H, W) at continuous cells (B, N, 2) = (x, y).

    Interpolating *after* the log, as the paper specifies. Cells must lie inside [0, W-1] x [0, H-1].
    """
    B, N, H, W = log_maps.shape
    x = cells[..., 0].clamp(0, W - 1)
    y = cells[..., 1].clamp(0, H - 1)
    x0 = x.floor().clamp(max=W - 2).long()
    y0 = y.floor().clamp(max=H - 2).long()
    fx, fy = x - x0, y - y0
    flat = log_maps.reshape(B, N, H * W)

    def at(yy, xx):
        return flat.gather(2, (yy * W + xx).unsqueeze(-1)).squeeze(-1)

    return (
        at(y0, x0) * (1 - fx) * (1 - fy)
        + at(y0, x0 + 1) * fx * (1 - fy)
        + at(y0 + 1, x0) * (1 - fx) * fy
        + at(y0 + 1, x0 + 1) * fx * fy
    )


def inside_plane(cells: torch.Tensor, size: tuple[int, int]) -> torch.Tensor:
    """(B, N) whether cells can be read bilinearly inside a plane of ``size`` = (W, H); NaN is outside."""
    W, H = size
    x, y = cells[..., 0], cells[..., 1]
    return (x >= 0) & (x <= W - 1) & (y >= 0) & (y <= H - 1)


def nre_loss(log_maps: torch.Tensor, cells: torch.Tensor, valid: torch.Tensor) -> tuple[torch.Tensor, dict[str, int]]:
    """Mean NRE = -ln C_T(K_C omega(...)) over valid keypoints whose ground-truth correspondent lies in
    the padded plane; those outside it (or behind the target camera, NaN cells) are excluded and counted.

    Returns (loss, {"used": n, "outside": n}).
    """
    H, W = log_maps.shape[-2:]
    ok = valid & inside_plane(cells, (W, H))
    stats = {"used": int(ok.sum()), "outside": int((valid & ~ok).sum())}
    if stats["used"] == 0:
        return log_maps.sum() * 0.0, stats
    nre = -read_log_maps(log_maps, torch.where(ok[..., None], cells, torch.zeros_like(cells)))
    return nre[ok].mean(), stats


def truncated_read(log_maps: torch.Tensor, cells: torch.Tensor, log_omega: float) -> torch.Tensor:
    """(B, N) NRE of maps (B, N, H, W) at cells (B, N, 2) as the estimator reads it (pose/nre.py truncated_nre):
    at most ln|Omega|, and ln|Omega| outside the plane or at NaN cells (behind the camera), with no gradient there."""
    H, W = log_maps.shape[-2:]
    inside = inside_plane(cells, (W, H))
    nre = -read_log_maps(log_maps.clamp(min=-log_omega), torch.where(inside[..., None], cells, torch.zeros_like(cells)))
    return torch.where(inside, nre.clamp(max=log_omega), torch.full_like(nre, log_omega))


def pose_contrast_loss(log_maps: torch.Tensor, cells: torch.Tensor, negative_cells: torch.Tensor, valid: torch.Tensor,
                       keypoint_weights: torch.Tensor, temperature: float = 0.25) -> tuple[torch.Tensor, int]:
    """How much a pair's maps, summed as the estimator sums them, prefer a wrong pose's cells ``negative_cells``
    (B, N, 2; NaN where the pair has none) to the truth's ``cells``: softplus((NRE at the truth - NRE at the wrong
    pose) / temperature), each NRE the ``keypoint_weights`` (B, N)-weighted mean over the valid keypoints inside the
    plane at either, truncated as the estimator truncates it; averaged over the pairs with a negative. The NRE loss
    scores each keypoint alone; hidden keypoints whose maps share one error all pull one wrong pose, and only a loss
    over the pair's keypoints together sees it.

    Returns (loss, number of pairs with a negative)."""
    H, W = log_maps.shape[-2:]
    log_omega = math.log(H * W + 1)
    used = valid & (inside_plane(cells, (W, H)) | inside_plane(negative_cells, (W, H)))
    has_negative = torch.isfinite(negative_cells).any(-1).any(-1) & used.any(-1)
    if not bool(has_negative.any()):
        return log_maps.sum() * 0.0, 0
    weights = keypoint_weights * used
    gap = truncated_read(log_maps, cells, log_omega) - truncated_read(log_maps, negative_cells, log_omega)
    mean_gap = (gap * weights).sum(-1) / weights.sum(-1).clamp(min=1e-9)
    return F.softplus(mean_gap[has_negative] / temperature).mean(), int(has_negative.sum())


def assignment_loss(in_image_log_maps: torch.Tensor, cells: torch.Tensor, labels: torch.Tensor, valid: torch.Tensor,
                    pad: tuple[int, int], feature_size: tuple[int, int]) -> tuple[torch.Tensor, int]:
    """LightGlue's matching loss on the lighterglue head's in-image maps (B, N, h*w): the mean -ln of the map
    at the query cell nearest the ground truth, over valid identified keypoints. ``cells`` (B, N, 2) are on
    the padded plane (``pad`` cells a side); ``feature_size`` = (w, h). Unlike the NRE loss it reads the map
    at one cell, not between four, so it rewards a one-cell peak on the right cell rather than a flatter map.

    Returns (loss, number of keypoints used)."""
    w, h = feature_size
    ok = valid & (labels == Label.IDENTIFIED) & torch.isfinite(cells).all(-1)
    if not bool(ok.any()):
        return in_image_log_maps.sum() * 0.0, 0
    xy = torch.where(ok[..., None], cells, torch.zeros_like(cells)) - cells.new_tensor(pad)
    x = xy[..., 0].round().clamp(0, w - 1).long()
    y = xy[..., 1].round().clamp(0, h - 1).long()
    picked = in_image_log_maps.gather(2, (y * w + x).unsqueeze(-1)).squeeze(-1)
    return -picked[ok].mean(), int(ok.sum())


VISIBILITY_TARGETS = ("identified", "peak")  # what visibility_loss teaches (OptimConfig.visibility_target)
PEAK_RADIUS_CELLS = 1.5  # visibility target "peak": the map's argmax within this many cells of the truth


def visibility_targets(kind: str, labels: torch.Tensor, log_maps: torch.Tensor, cells: torch.Tensor) -> torch.Tensor:
    """(B, N) float 0/1 targets of the visibility gate: "identified" the covisibility label (1 for
    identified, 0 for inpainted and outpainted); "peak" whether the map's argmax lies within
    PEAK_RADIUS_CELLS of the ground-truth cell, whatever the label (a map whose peak is wrong offers
    the pose estimator a false correspondence, a keypoint seen or not)."""
    if kind == "identified":
        return (labels == Label.IDENTIFIED).float()
    peak = cell_xy(log_maps.detach().flatten(2).argmax(-1), log_maps.shape[-1])
    distance = (peak - cells).norm(dim=-1)  # NaN cells (no correspondent) compare False
    return (distance <= PEAK_RADIUS_CELLS).float()


def visibility_loss(visibility_logits: torch.Tensor, targets: torch.Tensor, valid: torch.Tensor) -> torch.Tensor:
    """Binary cross-entropy of each keypoint's visibility logit (B, N) against its target (B, N), 0 or 1
    (visibility_targets), over valid keypoints. It teaches a visibility gate which keypoints' maps to trust."""
    if not bool(valid.any()):
        return visibility_logits.sum() * 0.0
    return torch.nn.functional.binary_cross_entropy_with_logits(visibility_logits[valid], targets[valid])
