"""Training pairs: pairs of frames with visual overlap in a range, turned into network inputs and
ground-truth correspondents in the target's padded plane."""

from __future__ import annotations

import hashlib
import logging
from dataclasses import dataclass
from pathlib import Path
from typing import Sequence

import numpy as np
import torch

import cv2

from ..covisibility import Label, grid_keypoints, label_keypoints
from ..data.dataset import Dataset
from ..data.frame import Frame
from ..errors import DatasetError
from ..geometry import Size, in_image, lift, relative_pose, warp
from ..model.plane import MapPlane
from ..covisibility import frame_overlaps

# Training's keypoint grid cell (network pixels; DataConfig.grid_cell): sparser than match's (MatchOptions.grid_cell)
# so that a pair's keypoints_per_pair spread over the whole source image.
TRAINING_GRID_CELL = 16

logger = logging.getLogger(__name__)


@dataclass
class PairSample:
    source: np.ndarray  # (H, W, 3) uint8
    target: np.ndarray
    keypoints: np.ndarray  # (N, 2) float32 source pixels
    cells: np.ndarray  # (N, 2) float32 ground-truth correspondent in plane cells; NaN behind the camera
    labels: np.ndarray  # (N,) int8 covisibility Label
    valid: np.ndarray  # (N,) bool, False for padding keypoints
    overlap: float
    names: tuple[str, str]
    # What the estimator needs to pose the pair from its maps (train/hard_negatives.py): each keypoint's 3D point
    # in the source camera (N, 3) and the target's intrinsics (3, 3) at the network size; None for a homography pair
    points3d: np.ndarray | None = None
    target_K: np.ndarray | None = None


def pair_overlaps(dataset: Dataset, cache_dir: Path | None = None) -> np.ndarray:
    """Visual-overlap matrix of a dataset's frames, cached on disk by dataset content."""
    frames = dataset.frames
    # Resolved paths: the same frames named from another folder ("../outputs" vs "outputs") hit the same file.
    key = hashlib.sha1("\n".join(f"{f.color_path.resolve()}:{f.cam_from_world.tobytes().hex()}" for f in frames).encode()).hexdigest()[:16]
    cache = cache_dir / f"overlap-{key}.npy" if cache_dir else None
    if cache is not None and cache.is_file():
        return np.load(cache)
    overlap = frame_overlaps(frames, frames)
    if cache is not None:
        cache.parent.mkdir(parents=True, exist_ok=True)
        np.save(cache, overlap)
    return overlap


class PairSource:
    """The ordered pairs (source i, target j) of one dataset whose overlap lies in ``overlap_range``."""

    def __init__(self, dataset: Dataset, overlap_range: tuple[float, float], cache_dir: Path | None = None,
                 crop: float = 0.0, time_range: tuple[float, float] = (0.0, 1.0), max_frame_gap: int | None = None,
                 homography: float = 0.0, roll: float = 0.0):
        self.dataset = dataset
        self.crop = crop  # probability that a pair is cut to windows on opposite sides (see Window.opposite_windows)
        self.roll = roll  # the largest roll of a pair's target camera about its optical axis, degrees (rolled_target)
        self.homography = homography  # probability that a sample is a homography pair of one frame
        frames = [f for f in dataset.frames if f.has_depth and f.has_pose]
        # A share of the sequence in capture order: one walk split in two by time trains on one half
        # and validates on the other.
        lo_t, hi_t = (int(round(t * len(frames))) for t in time_range)
        self.frames = frames[lo_t:hi_t]
        if not self.frames:
            raise DatasetError(dataset.root, f"no frame with depth and pose in the time range {time_range}")
        overlap = pair_overlaps(Dataset(dataset.root, dataset.layout, self.frames), cache_dir)
        lo, hi = overlap_range
        i, j = np.nonzero((overlap >= lo) & (overlap <= hi))
        keep = i != j
        if max_frame_gap is not None:
            # Tracking that drifts on revisits gives pairs far apart in time poses that disagree with
            # their images; near pairs agree (HoloLens: 19 of 20 pairs 2-12 frames apart).
            keep &= np.abs(i - j) <= max_frame_gap
        self.pairs = np.stack([i[keep], j[keep]], 1)
        self.overlaps = overlap[i[keep], j[keep]]
        if len(self.pairs) == 0:
            raise DatasetError(dataset.root, f"no pair of frames has an overlap in {lo:.2f}-{hi:.2f}"
                               + (f" within {max_frame_gap} frames" if max_frame_gap is not None else ""))

    def __len__(self) -> int:
        return len(self.pairs)


@dataclass(frozen=True)
class Window:
    """A crop of a frame: the frame resized to ``image_size / scale`` and cut at an anchor
    (0 = left/top edge, 1 = right/bottom edge) to exactly ``image_size``; scale 1 = the whole frame."""

    scale: float = 1.0
    anchor: tuple[float, float] = (0.5, 0.5)

    def load(self, frame: Frame, image_size: Size) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Colour, depth and intrinsics of the window, at ``image_size``."""
        w, h = image_size
        if self.scale >= 1.0:
            return frame.load_color(image_size), frame.load_depth(image_size), frame.intrinsics(image_size)
        big = (int(round(w / self.scale)), int(round(h / self.scale)))
        x0, y0 = int(round(self.anchor[0] * (big[0] - w))), int(round(self.anchor[1] * (big[1] - h)))
        K = frame.intrinsics(big)
        K[0, 2] -= x0  # a crop only moves the principal point
        K[1, 2] -= y0
        color = frame.load_color(big)[y0 : y0 + h, x0 : x0 + w]
        depth = frame.load_depth(big)[y0 : y0 + h, x0 : x0 + w]
        return np.ascontiguousarray(color), np.ascontiguousarray(depth), K

    @staticmethod
    def opposite_windows(rng: np.random.Generator, scale: tuple[float, float] = (0.55, 0.8)) -> tuple["Window", "Window"]:
        """Source and target windows at opposite horizontal edges: a real pair of high overlap becomes
        one of lower overlap, whose lost keypoints are outpainted, with ground truth from real depth."""
        f = float(rng.uniform(*scale))
        side, ay = float(rng.integers(2)), float(rng.uniform())
        return Window(f, (side, ay)), Window(f, (1.0 - side, ay))


def build_sample(
    source: Frame,
    target: Frame,
    image_size: Size,
    plane: MapPlane,
    n_keypoints: int,
    rng: np.random.Generator,
    grid_cell: int = TRAINING_GRID_CELL,
    overlap: float = float("nan"),
    jitter: bool = False,
    windows: tuple[Window, Window] = (Window(), Window()),
    roll_degrees: float = 0.0,
) -> PairSample:
    """Network inputs and ground truth for one pair at ``image_size``; keypoints on the grid,
    ``n_keypoints`` drawn at random (padded with invalid ones when the grid has fewer); the target camera
    rolled by ``roll_degrees`` about its optical axis (rolled_target)."""
    color_s, depth_s, K_s = windows[0].load(source, image_size)
    color_t, depth_t, K_t = windows[1].load(target, image_size)
    T = relative_pose(target.cam_from_world, source.cam_from_world)
    seen = None
    if roll_degrees:
        color_t, depth_t, seen, T = rolled_target(color_t, depth_t, K_t, T, roll_degrees)
    points = grid_keypoints(depth_s, grid_cell)
    if len(points) == 0:
        raise DatasetError(source.depth_path, "no keypoint with valid, smooth depth")
    points, valid = draw_keypoints(points, n_keypoints, rng)
    d = depth_s[points[:, 1].astype(int), points[:, 0].astype(int)]
    uv, z = warp(points, d, K_s, K_t, T)
    # the points in the source camera: the world of a training pair, with the target's pose T
    points3d = lift(points.astype(np.float64), d.astype(np.float64), K_s)
    cells = plane.pixel_to_cell(uv)
    cells[~(z > 1e-6)] = np.nan
    labels = label_keypoints(points, depth_s, K_s, depth_t, K_t, T)
    if seen is not None:
        labels = outpaint_unseen(labels, uv, z, seen)
    images = [color_s, color_t]
    if jitter:
        images = [_jitter(im, rng) for im in images]
    return PairSample(
        source=images[0],
        target=images[1],
        keypoints=points.astype(np.float32),
        cells=cells.astype(np.float32),
        labels=labels,
        valid=valid,
        overlap=float(overlap),
        names=(source.name, target.name),
        points3d=points3d.astype(np.float32),
        target_K=np.asarray(K_t, np.float64),
    )


def rolled_target(color: np.ndarray, depth: np.ndarray, K: np.ndarray, target_from_source: np.ndarray, degrees: float
                  ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """The target image as its camera would see it rolled by ``degrees`` about its optical axis: the image warped
    by K R K^-1 (exact for a rotation about the centre of projection; depth along the axis is unchanged), with
    black, depthless corners where the camera saw nothing -> (colour, depth, seen mask (H, W) bool, the new
    target_from_source). Why: TUM-like hand-held cameras roll; the rotation search turns only quarter turns."""
    a = np.deg2rad(degrees)
    R = np.array([[np.cos(a), -np.sin(a), 0.0], [np.sin(a), np.cos(a), 0.0], [0.0, 0.0, 1.0]])
    H = K @ R @ np.linalg.inv(K)  # K and OpenCV's warp alike put pixel centres at integers
    h, w = depth.shape
    rolled = cv2.warpPerspective(color, H, (w, h), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT)
    rolled_depth = cv2.warpPerspective(depth.astype(np.float32), H, (w, h), flags=cv2.INTER_NEAREST,
                                       borderMode=cv2.BORDER_CONSTANT)
    seen = cv2.warpPerspective(np.ones((h, w), np.uint8), H, (w, h), flags=cv2.INTER_NEAREST,
                               borderMode=cv2.BORDER_CONSTANT) > 0
    pose = np.eye(4)
    pose[:3, :3] = R
    return rolled, rolled_depth.astype(depth.dtype), seen, pose @ target_from_source


def outpaint_unseen(labels: np.ndarray, uv: np.ndarray, z: np.ndarray, seen: np.ndarray) -> np.ndarray:
    """``labels`` (N,) with OUTPAINTED for the keypoints whose target pixel ``uv`` (N, 2; NaN or behind the camera
    where z <= 0) is inside the image where ``seen`` (H, W) is False: a rolled image's corners were never seen."""
    h, w = seen.shape
    inside = np.flatnonzero(in_image(uv, (w, h)) & (z > 1e-6))
    ix = np.clip(np.rint(uv[inside, 0]), 0, w - 1).astype(np.intp)
    iy = np.clip(np.rint(uv[inside, 1]), 0, h - 1).astype(np.intp)
    labels = labels.copy()
    labels[inside[~seen[iy, ix]]] = Label.OUTPAINTED
    return labels


def draw_keypoints(points: np.ndarray, n_keypoints: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """``n_keypoints`` of ``points`` drawn at random (order kept), padded with invalid copies of the first
    when there are fewer; (points, valid)."""
    if len(points) > n_keypoints:
        points = points[np.sort(rng.choice(len(points), n_keypoints, replace=False))]
    valid = np.zeros(n_keypoints, bool)
    valid[: len(points)] = True
    return np.concatenate([points, np.repeat(points[:1], n_keypoints - len(points), 0)]), valid


def _jitter(image: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """Photometric augmentation: brightness, contrast and a colour cast."""
    x = image.astype(np.float32)
    mean = x.mean()
    x = (x - mean) * rng.uniform(0.75, 1.25) + mean * rng.uniform(0.75, 1.25)
    x *= rng.uniform(0.92, 1.08, 3)
    return np.clip(x, 0, 255).astype(np.uint8)


def build_homography_sample(
    frame: Frame,
    image_size: Size,
    plane: MapPlane,
    n_keypoints: int,
    rng: np.random.Generator,
    grid_cell: int = TRAINING_GRID_CELL,
    jitter: bool = False,
) -> PairSample:
    """A pair cut from one real frame: the source a window at one side, the target a perspective-distorted
    window at the other side, both inside the frame (no black borders). The ground truth of every
    source keypoint is the homography between them, extrapolated outside the target: keypoints it
    sends outside the target image are outpainted, the rest identified (a plane has nothing hidden)."""
    w, h = image_size
    full = frame.load_color((2 * w, 2 * h))  # twice the network size, so both windows keep detail
    W, H = full.shape[1], full.shape[0]
    f = float(rng.uniform(0.5, 0.75))  # window side as a share of the frame
    side = int(rng.integers(2))
    ay = float(rng.uniform())
    ww, wh = f * W, f * H

    def window(ax: float) -> np.ndarray:
        x0, y0 = ax * (W - ww), ay * (H - wh)
        return np.array([[x0, y0], [x0 + ww, y0], [x0 + ww, y0 + wh], [x0, y0 + wh]])

    src_quad = window(float(side))
    # The target window: at the other side, corners moved by up to 12% of its size (perspective),
    # rotated and scaled a little, kept inside the frame.
    centre = window(1.0 - side).mean(0)
    angle = float(rng.uniform(-0.25, 0.25))
    scale = float(rng.uniform(0.8, 1.0))
    rot = np.array([[np.cos(angle), -np.sin(angle)], [np.sin(angle), np.cos(angle)]])
    tgt_quad = (window(1.0 - side) - centre) @ rot.T * scale + centre
    tgt_quad += rng.uniform(-0.12, 0.12, (4, 2)) * [ww, wh]
    tgt_quad = np.clip(tgt_quad, 0, [W - 1, H - 1])
    corners = np.array([[0, 0], [w, 0], [w, h], [0, h]], np.float64) - 0.5  # pixel-centre convention
    to_src = cv2.getPerspectiveTransform(corners.astype(np.float32), (src_quad - 0.5).astype(np.float32))
    to_tgt = cv2.getPerspectiveTransform(corners.astype(np.float32), (tgt_quad - 0.5).astype(np.float32))
    flags = cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP
    source = cv2.warpPerspective(full, to_src, (w, h), flags=flags, borderMode=cv2.BORDER_REFLECT)
    target = cv2.warpPerspective(full, to_tgt, (w, h), flags=flags, borderMode=cv2.BORDER_REFLECT)

    points, valid = draw_keypoints(grid_keypoints(np.ones((h, w)), grid_cell), n_keypoints, rng)  # a plane: every cell
    src_to_tgt = np.linalg.inv(to_tgt) @ to_src
    uvw = np.c_[points, np.ones(len(points))] @ src_to_tgt.T
    uv = uvw[:, :2] / uvw[:, 2:]
    cells = plane.pixel_to_cell(uv)
    cells[~(uvw[:, 2] > 1e-9)] = np.nan
    labels = np.where(in_image(uv, image_size), Label.IDENTIFIED, Label.OUTPAINTED).astype(np.int8)
    images = [source, target]
    if jitter:
        images = [_jitter(im, rng) for im in images]
    return PairSample(images[0], images[1], points.astype(np.float32), cells.astype(np.float32), labels, valid,
                      float("nan"), (frame.name, frame.name + "#homography"))


class PairSampler:
    """Deterministic pair sampling: sample (step, k) depends only on the seed, so resuming repeats it."""

    def __init__(self, sources: Sequence[PairSource], weights: Sequence[float], image_size: Size, plane: MapPlane,
                 n_keypoints: int, seed: int, grid_cell: int = TRAINING_GRID_CELL):
        self.sources = list(sources)
        w = np.asarray(weights, dtype=np.float64)
        self.weights = w / w.sum()
        self.image_size, self.plane, self.n_keypoints = image_size, plane, n_keypoints
        self.seed, self.grid_cell = seed, grid_cell

    def sample(self, step: int, k: int, jitter: bool = True) -> PairSample:
        rng = np.random.default_rng([self.seed, step, k])
        for _ in range(20):
            src = self.sources[rng.choice(len(self.sources), p=self.weights)]
            p = rng.integers(len(src))
            i, j = src.pairs[p]
            if src.homography > 0 and rng.random() < src.homography:
                try:
                    return build_homography_sample(src.frames[i], self.image_size, self.plane, self.n_keypoints, rng,
                                                   self.grid_cell, jitter)
                except DatasetError as err:
                    logger.warning("skipping training pair: %s", err)
                    continue
            # No draw when crop is 0, so the pairs of configs without it stay what they were.
            cropped = src.crop > 0 and rng.random() < src.crop
            windows = Window.opposite_windows(rng) if cropped else (Window(), Window())
            roll = float(rng.uniform(-src.roll, src.roll)) if src.roll > 0 else 0.0  # no draw without roll, as crop
            try:
                return build_sample(src.frames[i], src.frames[j], self.image_size, self.plane, self.n_keypoints, rng,
                                    self.grid_cell, float("nan") if cropped else src.overlaps[p], jitter, windows, roll)
            except DatasetError as err:  # a bad frame is skipped, never the end of training
                logger.warning("skipping training pair: %s", err)
        raise RuntimeError("20 training pairs in a row failed to load; see the warnings above")


def collate(samples: Sequence[PairSample]) -> dict[str, torch.Tensor]:
    def images(key):
        return torch.from_numpy(np.stack([getattr(s, key) for s in samples])).permute(0, 3, 1, 2).float() / 255.0

    def geometry(key, shape):  # NaN for the samples without it (homography pairs)
        return torch.from_numpy(np.stack([np.full(shape, np.nan) if getattr(s, key) is None else getattr(s, key)
                                          for s in samples]).astype(np.float32))

    n = len(samples[0].keypoints)
    return {
        "source": images("source"),
        "target": images("target"),
        "keypoints": torch.from_numpy(np.stack([s.keypoints for s in samples])),
        "cells": torch.from_numpy(np.stack([s.cells for s in samples])),
        "labels": torch.from_numpy(np.stack([s.labels for s in samples]).astype(np.int64)),
        "valid": torch.from_numpy(np.stack([s.valid for s in samples])),
        "points3d": geometry("points3d", (n, 3)),
        "target_K": geometry("target_K", (3, 3)),
    }
