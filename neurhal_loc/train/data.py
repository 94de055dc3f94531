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

from ..covisibility import grid_keypoints, label_keypoints
from ..data.dataset import Dataset
from ..data.frame import Frame
from ..errors import DatasetError
from ..geometry import Size, relative_pose, warp
from ..model.plane import MapPlane
from ..pairs import frame_overlaps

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

    def __init__(self, dataset: Dataset, overlap_range: tuple[float, float], cache_dir: Path | None = None):
        self.dataset = dataset
        self.frames = [f for f in dataset.frames if f.has_depth and f.has_pose]
        overlap = pair_overlaps(Dataset(dataset.root, dataset.layout, self.frames), cache_dir)
        lo, hi = overlap_range
        i, j = np.nonzero((overlap >= lo) & (overlap <= hi))
        keep = i != j
        self.pairs = np.stack([i[keep], j[keep]], 1)
        self.overlaps = overlap[i[keep], j[keep]]
        if len(self.pairs) == 0:
            raise DatasetError(dataset.root, f"no pair of frames has an overlap in {lo:.2f}-{hi:.2f}")

    def __len__(self) -> int:
        return len(self.pairs)


def build_sample(
    source: Frame,
    target: Frame,
    image_size: Size,
    plane: MapPlane,
    n_keypoints: int,
    rng: np.random.Generator,
    grid_cell: int = 16,
    overlap: float = float("nan"),
    jitter: bool = False,
) -> PairSample:
    """Network inputs and ground truth for one pair at ``image_size``; keypoints on the grid,
    ``n_keypoints`` drawn at random (padded with invalid ones when the grid has fewer)."""
    K_s, K_t = source.intrinsics(image_size), target.intrinsics(image_size)
    depth_s, depth_t = source.load_depth(image_size), target.load_depth(image_size)
    points = grid_keypoints(depth_s, grid_cell)
    if len(points) == 0:
        raise DatasetError(source.depth_path, "no keypoint with valid, smooth depth")
    if len(points) > n_keypoints:
        points = points[np.sort(rng.choice(len(points), n_keypoints, replace=False))]
    valid = np.zeros(n_keypoints, bool)
    valid[: len(points)] = True
    points = np.concatenate([points, np.repeat(points[:1], n_keypoints - len(points), 0)])
    d = depth_s[points[:, 1].astype(int), points[:, 0].astype(int)]
    T = relative_pose(target.cam_from_world, source.cam_from_world)
    uv, z = warp(points, d, K_s, K_t, T)
    cells = uv @ plane.K_C[:2, :2].T + plane.K_C[:2, 2]
    cells[~(z > 1e-6)] = np.nan
    labels = label_keypoints(points, depth_s, K_s, depth_t, K_t, T)
    images = [source.load_color(image_size), target.load_color(image_size)]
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
    )


def _jitter(image: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """Photometric augmentation: brightness, contrast and a colour cast."""
    x = image.astype(np.float32)
    mean = x.mean()
    x = (x - mean) * rng.uniform(0.75, 1.25) + mean * rng.uniform(0.75, 1.25)
    x *= rng.uniform(0.92, 1.08, 3)
    return np.clip(x, 0, 255).astype(np.uint8)


class PairSampler:
    """Deterministic pair sampling: sample (step, k) depends only on the seed, so resuming repeats it."""

    def __init__(self, sources: Sequence[PairSource], weights: Sequence[float], image_size: Size, plane: MapPlane,
                 n_keypoints: int, seed: int, grid_cell: int = 16):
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
            try:
                return build_sample(src.frames[i], src.frames[j], self.image_size, self.plane, self.n_keypoints, rng,
                                    self.grid_cell, src.overlaps[p], jitter)
            except DatasetError as err:  # a bad frame is skipped, never the end of training
                logger.warning("skipping training pair: %s", err)
        raise RuntimeError("20 training pairs in a row failed to load; see the warnings above")


def collate(samples: Sequence[PairSample]) -> dict[str, torch.Tensor]:
    def images(key):
        return torch.from_numpy(np.stack([getattr(s, key) for s in samples])).permute(0, 3, 1, 2).float() / 255.0

    return {
        "source": images("source"),
        "target": images("target"),
        "keypoints": torch.from_numpy(np.stack([s.keypoints for s in samples])),
        "cells": torch.from_numpy(np.stack([s.cells for s in samples])),
        "labels": torch.from_numpy(np.stack([s.labels for s in samples]).astype(np.int64)),
        "valid": torch.from_numpy(np.stack([s.valid for s in samples])),
    }
