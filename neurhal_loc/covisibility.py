"""Source keypoints, their labels (identified / inpainted / outpainted) and the visual overlap of pairs.

As the paper's appendix: keypoints lie on a regular grid of the source (16 px cells), dropping
invalid depth and depth discontinuities; a keypoint whose correspondent falls outside the target
image (or behind the target camera) is *outpainted*; one whose cyclic projection source -> target
-> source through the target depth fails is *inpainted* (occluded); the rest are *identified*.
The visual overlap of a pair is the minimum of its two covisibility ratios (share of identified
keypoints). Everything works at the depth maps' resolution: pass K for that resolution.
"""

from __future__ import annotations

from enum import IntEnum
from typing import TYPE_CHECKING, Sequence

import cv2
import numpy as np

from .geometry import Size, invert_pose, lift

if TYPE_CHECKING:
    from .data.frame import Frame


class Label(IntEnum):
    IDENTIFIED = 0
    INPAINTED = 1
    OUTPAINTED = 2


DEFAULT_CELL = 16
# Overlaps are defined on the 16 px grid of a 640-pixel-wide image, whatever the resolution scored at.
REFERENCE_WIDTH = 640
# A keypoint whose depth jumps by more than this fraction to a neighbour sits on a discontinuity.
DEFAULT_MAX_DEPTH_STEP = 0.1
# The correspondent is identified when the target depth agrees within this fraction ...
DEFAULT_DEPTH_TOLERANCE = 0.05
# ... and the cycle back to the source lands within this share of the source image width.
DEFAULT_CYCLE_TOLERANCE = 0.01


def grid_keypoints(
    depth: np.ndarray, cell: int = DEFAULT_CELL, max_depth_step: float = DEFAULT_MAX_DEPTH_STEP, first: int | None = None,
    checkerboard: bool = False,
) -> np.ndarray:
    """Keypoints (N, 2) on a regular grid of ``cell`` pixels, where depth is valid and smooth (no neighbour
    differs by more than ``max_depth_step`` relatively): at the cells' centres, or from pixel ``first`` on.
    ``checkerboard``: only the grid points whose row and column indices sum to an even number (half of them,
    each still on a cell of the grid)."""
    h, w = depth.shape
    first = cell // 2 if first is None else first
    xs = np.arange(first, w, cell)
    ys = np.arange(first, h, cell)
    gx, gy = np.meshgrid(xs, ys)
    d = depth[gy, gx]
    keep = np.isfinite(d)
    if checkerboard:
        column, row = np.meshgrid(np.arange(len(xs)), np.arange(len(ys)))
        keep &= (column + row) % 2 == 0
    padded = np.pad(depth, 1, constant_values=np.nan)
    for dy in (-1, 0, 1):
        for dx in (-1, 0, 1):
            if dx == 0 and dy == 0:
                continue
            nb = padded[gy + 1 + dy, gx + 1 + dx]
            with np.errstate(invalid="ignore"):
                keep &= ~(np.abs(nb - d) > max_depth_step * d)  # NaN neighbours do not count
    return np.stack([gx[keep], gy[keep]], -1).astype(np.float64)


def overlap_cell(width: int) -> int:
    """Grid cell at ``width`` pixels equivalent to the 16 px grid at 640 pixels (at least 2)."""
    return max(2, round(DEFAULT_CELL * width / REFERENCE_WIDTH))


def fill_depth_holes(depth: np.ndarray, radius: int = 2) -> np.ndarray:
    """Depth where holes up to ``radius`` pixels from valid depth take the mean of their valid
    neighbours, so sparse sensor holes do not read as occlusions."""
    valid = np.isfinite(depth).astype(np.float32)
    values = np.where(valid > 0, depth, 0).astype(np.float32)
    k = 2 * radius + 1
    num = cv2.boxFilter(values, -1, (k, k), normalize=False, borderType=cv2.BORDER_CONSTANT)
    den = cv2.boxFilter(valid, -1, (k, k), normalize=False, borderType=cv2.BORDER_CONSTANT)
    with np.errstate(invalid="ignore", divide="ignore"):
        filled = np.where(den > 0, num / den, np.nan).astype(np.float32)
    return np.where(valid > 0, depth, filled)


def _labels_batch(
    points_src: np.ndarray,
    X_src: np.ndarray,
    K_src: np.ndarray,
    src_width: int,
    targets_from_src: np.ndarray,
    target_depths: np.ndarray,
    K_targets: np.ndarray,
    depth_tolerance: float,
    cycle_tolerance: float,
) -> np.ndarray:
    """Labels (B, N) of N source keypoints (pixels ``points_src``, camera points ``X_src``) in B targets.

    ``target_depths`` (B, h, w) are hole-filled depth maps, ``K_targets`` (B, 3, 3) their intrinsics.
    """
    B, h, w = target_depths.shape
    # float32: labels need ~1e-3 relative precision, and half the memory traffic is twice the speed.
    X_src = X_src.astype(np.float32)
    R, t = targets_from_src[:, :3, :3].astype(np.float32), targets_from_src[:, :3, 3].astype(np.float32)
    K_targets = K_targets.astype(np.float32)
    # Dense (B, N) arrays and batched matmuls throughout: einsum was 70% of the time here.
    X_t = np.matmul(X_src, np.swapaxes(R, 1, 2)) + t[:, None, :]
    z = X_t[..., 2]
    f = np.stack([K_targets[:, 0, 0], K_targets[:, 1, 1]], -1)[:, None, :]
    c = K_targets[:, None, :2, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        uv = X_t[..., :2] / z[..., None] * f + c
        ix = np.rint(uv[..., 0])
        iy = np.rint(uv[..., 1])
        inside = (z > 1e-6) & (ix >= 0) & (ix <= w - 1) & (iy >= 0) & (iy <= h - 1)
    b, n = np.nonzero(inside)
    d_t = np.full(z.shape, np.nan, dtype=np.float32)
    d_t[b, n] = target_depths[b, iy[b, n].astype(np.intp), ix[b, n].astype(np.intp)]
    # Cycle: lift the target pixel with the target's depth and bring it back to the source
    # (x_src = R^T (x_t - t), i.e. (x_t - t) @ R in row form).
    rays = (uv - c) / f
    X_back_t = np.concatenate([rays * d_t[..., None], d_t[..., None]], -1)
    X_back = np.matmul(X_back_t - t[:, None, :], R)
    with np.errstate(divide="ignore", invalid="ignore"):
        uv_back = X_back[..., :2] / X_back[..., 2:3] * np.float32([K_src[0, 0], K_src[1, 1]]) + K_src[:2, 2].astype(np.float32)
        diff = uv_back - points_src[None].astype(np.float32)
        cycle_err = np.sqrt(diff[..., 0] ** 2 + diff[..., 1] ** 2)
        ok = (np.abs(d_t - z) <= depth_tolerance * z) & (cycle_err <= max(cycle_tolerance * src_width, 1.0))
    labels = np.where(inside, np.where(ok, Label.IDENTIFIED, Label.INPAINTED), Label.OUTPAINTED).astype(np.int8)
    return labels


def label_keypoints(
    points: np.ndarray,
    depth_source: np.ndarray,
    K_source: np.ndarray,
    depth_target: np.ndarray,
    K_target: np.ndarray,
    target_from_source: np.ndarray,
    depth_tolerance: float = DEFAULT_DEPTH_TOLERANCE,
    cycle_tolerance: float = DEFAULT_CYCLE_TOLERANCE,
) -> np.ndarray:
    """Label (N,) of each source keypoint in the target: a ``Label`` value."""
    ix, iy = np.rint(points[:, 0]).astype(np.intp), np.rint(points[:, 1]).astype(np.intp)
    X_src = lift(points, depth_source[iy, ix], K_source)
    return _labels_batch(
        points,
        X_src,
        K_source,
        depth_source.shape[1],
        target_from_source[None],
        fill_depth_holes(depth_target)[None],
        np.asarray(K_target, dtype=np.float64)[None],
        depth_tolerance,
        cycle_tolerance,
    )[0]


def label_counts(labels: np.ndarray) -> dict[str, int]:
    return {label.name.lower(): int((labels == label).sum()) for label in Label}


def covisibility_ratios(
    depths: Sequence[np.ndarray],
    Ks: Sequence[np.ndarray],
    cam_from_world: Sequence[np.ndarray],
    cell: int = DEFAULT_CELL,
    max_depth_step: float = DEFAULT_MAX_DEPTH_STEP,
    depth_tolerance: float = DEFAULT_DEPTH_TOLERANCE,
    cycle_tolerance: float = DEFAULT_CYCLE_TOLERANCE,
    sources: Sequence[int] | None = None,
    chunk_points: int = 2_000_000,
) -> np.ndarray:
    """Matrix R (S, N): R[i, j] = share of source i's keypoints identified in frame j.

    All depth maps must share one size; ``Ks`` are their intrinsics. ``sources`` limits the rows
    (default: all frames). Targets are processed in chunks of about ``chunk_points`` points.
    """
    depths = np.stack([np.asarray(d, dtype=np.float32) for d in depths])
    Ks = np.stack([np.asarray(K, dtype=np.float64) for K in Ks])
    poses = np.stack([np.asarray(T, dtype=np.float64) for T in cam_from_world])
    filled = np.stack([fill_depth_holes(d) for d in depths])
    n_frames, h, w = depths.shape
    sources = range(n_frames) if sources is None else sources
    ratios = np.zeros((len(sources), n_frames), dtype=np.float32)
    for row, i in enumerate(sources):
        points = grid_keypoints(depths[i], cell, max_depth_step)
        if len(points) == 0:
            continue
        ix, iy = points[:, 0].astype(np.intp), points[:, 1].astype(np.intp)
        X_src = lift(points, depths[i][iy, ix], Ks[i])
        targets_from_src = poses @ invert_pose(poses[i])
        step = max(1, chunk_points // len(points))
        for j0 in range(0, n_frames, step):
            sl = slice(j0, min(n_frames, j0 + step))
            labels = _labels_batch(
                points, X_src, Ks[i], w, targets_from_src[sl], filled[sl], Ks[sl], depth_tolerance, cycle_tolerance
            )
            ratios[row, sl] = (labels == Label.IDENTIFIED).mean(axis=1)
    return ratios


def overlap_matrix(ratios: np.ndarray) -> np.ndarray:
    """Visual overlap of every pair: min of the two covisibility ratios (square ``ratios``)."""
    return np.minimum(ratios, ratios.T)


def load_for_covisibility(frames: Sequence, size: Size) -> tuple[list[np.ndarray], list[np.ndarray], list[np.ndarray]]:
    """Depth maps at ``size`` with their intrinsics and poses, for ``covisibility_ratios``."""
    depths = [f.load_depth(size) for f in frames]
    Ks = [f.intrinsics(size) for f in frames]
    poses = [f.cam_from_world for f in frames]
    return depths, Ks, poses


# Overlap bins of the evaluation sets: 2%-80% as the paper's 2,500-pair test sets.
DEFAULT_BINS = (0.02, 0.1, 0.2, 0.3, 0.4, 0.5, 0.6, 0.7, 0.8)
OVERLAP_DEPTH_SIZE_WIDTH = 160  # overlaps are scored at this depth width (same result as full size within 0.01)


def frame_overlaps(queries: Sequence[Frame], references: Sequence[Frame]) -> np.ndarray:
    """(Q, R) visual overlap (min of both covisibility ratios) of every query-reference pair."""
    frames = list({f.name: f for f in [*queries, *references]}.values())
    index = {f.name: i for i, f in enumerate(frames)}
    w, h = frames[0].image_size
    size = (OVERLAP_DEPTH_SIZE_WIDTH, max(1, round(h * OVERLAP_DEPTH_SIZE_WIDTH / w)))
    overlap = overlap_matrix(covisibility_ratios(*load_for_covisibility(frames, size), cell=overlap_cell(size[0])))
    qi = [index[q.name] for q in queries]
    ri = [index[r.name] for r in references]
    return overlap[np.ix_(qi, ri)]
