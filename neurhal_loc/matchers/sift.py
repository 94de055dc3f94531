"""OpenCV SIFT with mutual nearest neighbours and Lowe's ratio test."""

from __future__ import annotations

import cv2
import numpy as np

from .base import LocalFeatures


class SiftMatcher:
    name = "sift"

    def __init__(self, max_keypoints: int = 2048, ratio: float = 0.8):
        self.sift = cv2.SIFT_create(nfeatures=max_keypoints)
        self.ratio = ratio

    def extract(self, rgb: np.ndarray) -> LocalFeatures:
        """SIFT keypoints, responses and 128-d descriptors of an RGB uint8 image."""
        gray = cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY)
        size = (rgb.shape[1], rgb.shape[0])
        kps, desc = self.sift.detectAndCompute(gray, None)
        if desc is None or not kps:
            return LocalFeatures.empty(128, size)
        pts = np.array([k.pt for k in kps], np.float32)
        scores = np.array([k.response for k in kps], np.float32)
        return LocalFeatures(pts, scores, desc.astype(np.float32), size)

    def match(self, f0: LocalFeatures, f1: LocalFeatures) -> tuple[np.ndarray, np.ndarray]:
        """(matches0 (N0,) index into 1 or -1, scores0 (N0,)) with the ratio test and a mutual check."""
        desc0, desc1 = f0.descriptors, f1.descriptors
        matches0 = np.full(len(desc0), -1, np.int32)
        scores0 = np.zeros(len(desc0), np.float32)
        if len(desc0) < 2 or len(desc1) < 2:
            return matches0, scores0
        # L2 distances via the dot-product identity (SIFT descriptors are not unit length)
        d2 = (desc0**2).sum(1)[:, None] + (desc1**2).sum(1)[None] - 2 * desc0 @ desc1.T
        dist = np.sqrt(np.maximum(d2, 0))
        nn01 = np.argpartition(dist, 1, axis=1)[:, :2]
        first = np.take_along_axis(dist, nn01, 1)
        order = np.argsort(first, 1)
        best = np.take_along_axis(nn01, order, 1)[:, 0]
        d_best, d_second = np.sort(first, 1).T
        nn10 = dist.argmin(0)
        ok = (d_best < self.ratio * d_second) & (nn10[best] == np.arange(len(desc0)))
        matches0[ok] = best[ok]
        scores0[ok] = 1.0 - d_best[ok] / np.maximum(d_second[ok], 1e-9)
        return matches0, scores0
