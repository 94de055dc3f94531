"""What a local-feature matcher gives: features per image, then matches between two images' features."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass
class LocalFeatures:
    keypoints: np.ndarray  # (N, 2) pixels of the image the matcher saw, OpenCV convention
    scores: np.ndarray  # (N,)
    descriptors: np.ndarray  # (N, D)
    image_size: tuple[int, int]  # (width, height) the matcher saw

    @classmethod
    def empty(cls, dim: int, image_size: tuple[int, int]) -> "LocalFeatures":
        return cls(np.zeros((0, 2), np.float32), np.zeros(0, np.float32), np.zeros((0, dim), np.float32), image_size)
