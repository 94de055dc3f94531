"""LO-RANSAC PnP baseline through pycolmap, on 2D-3D correspondences.

pycolmap returns a pose even for pure noise (None only below 3 points), so fewer inliers than
``min_inliers`` is a failure here. Pixels enter pycolmap in COLMAP's convention (+0.5).
"""

from __future__ import annotations

import signal
import threading
import time
from dataclasses import dataclass

import numpy as np

from ..geometry import make_pose


def _import_pycolmap():
    """pycolmap, without the glog handler its import puts on SIGTERM: a batch ended by a scheduler printed a
    35-line stack dump as if it had crashed (issue 32). The handler that was there before is put back."""
    main_thread = threading.current_thread() is threading.main_thread()  # signal.signal works there only
    before = signal.getsignal(signal.SIGTERM) if main_thread else None
    import pycolmap

    if main_thread:
        signal.signal(signal.SIGTERM, before if before is not None else signal.SIG_DFL)
    return pycolmap


pycolmap = _import_pycolmap()

DEFAULT_MAX_ERROR_PX = 12.0  # pycolmap's default; see the closing notes of the localize issue for measurements
DEFAULT_MIN_INLIERS = 12


@dataclass
class RansacResult:
    cam_from_world: np.ndarray | None
    inliers: int
    correspondences: int
    status: str
    seconds: float


def estimate_pose(points2d: np.ndarray, points3d: np.ndarray, K: np.ndarray, image_size: tuple[int, int],
                  max_error_px: float = DEFAULT_MAX_ERROR_PX, min_inliers: int = DEFAULT_MIN_INLIERS,
                  seed: int = 0) -> RansacResult:
    """cam_from_world from pixels (N, 2, OpenCV convention) and world points (N, 3)."""
    t0 = time.perf_counter()
    ok = np.all(np.isfinite(points2d), 1) & np.all(np.isfinite(points3d), 1)
    points2d, points3d = points2d[ok], points3d[ok]
    n = len(points2d)
    if n < 3:
        return RansacResult(None, 0, n, f"fewer than 3 valid correspondences ({n})", time.perf_counter() - t0)
    camera = pycolmap.Camera(model="PINHOLE", width=int(image_size[0]), height=int(image_size[1]),
                             params=[K[0, 0], K[1, 1], K[0, 2] + 0.5, K[1, 2] + 0.5])
    options = {"ransac": {"max_error": float(max_error_px), "random_seed": int(seed)}}
    result = pycolmap.estimate_and_refine_absolute_pose(points2d.astype(np.float64) + 0.5, points3d.astype(np.float64),
                                                        camera, estimation_options=options)
    seconds = time.perf_counter() - t0
    if result is None:
        return RansacResult(None, 0, n, "pycolmap found no pose", seconds)
    inliers = int(result["num_inliers"])
    if inliers < min_inliers:
        return RansacResult(None, inliers, n, f"only {inliers} inliers (< {min_inliers})", seconds)
    M = result["cam_from_world"].matrix()
    return RansacResult(make_pose(M[:, :3], M[:, 3]), inliers, n, "ok", seconds)
