"""What a local-feature matcher gives: features per image, then matches between two images' features."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol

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


class Matcher(Protocol):
    """A local-feature matcher: built as ``Class(max_keypoints)`` in the process that runs it. It may also have a
    static ``check_installed()`` that raises a UsageError naming the install step when what it needs is missing
    (run once, before any pair)."""

    name: str

    def extract(self, rgb: np.ndarray) -> LocalFeatures:
        """Features of an RGB uint8 image (H, W, 3), keypoints in its pixels."""

    def match(self, f0: LocalFeatures, f1: LocalFeatures) -> tuple[np.ndarray, np.ndarray]:
        """(matches0 (N0,) int32: index into f1's keypoints or -1, scores0 (N0,) float32)."""
