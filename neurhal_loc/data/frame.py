"""The Frame record: one image of a dataset, with what is known about it."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..errors import DatasetError
from ..geometry import Size, intrinsics_matrix, nearest_rotation, rigidity_problem, scale_intrinsics
from ..naming import name_problem, printable
from . import io


@dataclass(frozen=True, eq=False)
class Frame:
    """One image of a dataset.

    ``K`` belongs to the colour image at ``image_size`` (width, height). A reference frame has a
    depth map and a ``cam_from_world`` pose; a query may have neither. The depth map is the colour
    image's depth, possibly at another resolution (its intrinsics are ``K`` scaled to its size), unless
    ``depth_K`` is set: then it was taken by a depth camera with that K (at ``image_size``) beside the
    colour one, and ``load_depth`` registers it to the colour camera (7-Scenes' Kinect).
    """

    name: str
    color_path: Path
    K: np.ndarray
    image_size: Size
    depth_path: Path | None = None
    cam_from_world: np.ndarray | None = None
    depth_scale: float = 0.001
    depth_K: np.ndarray | None = None

    @property
    def has_depth(self) -> bool:
        return self.depth_path is not None

    @property
    def has_pose(self) -> bool:
        return self.cam_from_world is not None

    def intrinsics(self, size: Size | None = None) -> np.ndarray:
        """Intrinsics of the image resized to ``size`` (default: its own size)."""
        if size is None or tuple(size) == tuple(self.image_size):
            return self.K.copy()
        return scale_intrinsics(self.K, self.image_size, size)

    def load_color(self, size: Size | None = None) -> np.ndarray:
        """RGB uint8 (H, W, 3) at ``size`` (default: the image's own size)."""
        return io.read_color(self.color_path, size)

    def load_depth(self, size: Size | None = None) -> np.ndarray:
        """Depth in metres (H, W) float32, NaN invalid, at ``size`` (default: the colour image size), seen
        from the colour camera (``intrinsics(size)``)."""
        if self.depth_path is None:
            raise DatasetError(self.color_path, f"frame {self.name} has no depth map")
        depth = io.read_depth(self.depth_path, self.depth_scale)
        depth_size = (depth.shape[1], depth.shape[0])
        problem = io.depth_size_problem(self.image_size, depth_size)
        if problem:
            raise DatasetError(self.depth_path, problem)
        size = size or self.image_size
        if self.depth_K is None:
            return io.resize_depth(depth, size)
        K_depth = scale_intrinsics(self.depth_K, self.image_size, depth_size)
        return io.register_depth(depth, K_depth, self.intrinsics(size), size)


def checked_pose(T: np.ndarray, path: Path) -> np.ndarray:
    """A rigid 4x4 pose with its rotation re-orthonormalised, or DatasetError naming ``path``."""
    problem = rigidity_problem(T)
    if problem:
        raise DatasetError(path, problem)
    T = np.array(T, dtype=np.float64)
    T[:3, :3] = nearest_rotation(T[:3, :3])
    return T


def checked_intrinsics(K: np.ndarray, path: Path) -> np.ndarray:
    """A pinhole 3x3 K with positive focal lengths, or DatasetError naming ``path``."""
    K = np.asarray(K, dtype=np.float64)
    if K.shape == (4,):
        K = intrinsics_matrix(*K)
    if K.shape == (4, 4):  # ScanNet writes 4x4 intrinsics
        K = K[:3, :3]
    if K.shape != (3, 3) or not np.all(np.isfinite(K)):
        raise DatasetError(path, f"intrinsics must be a finite 3x3 matrix or fx fy cx cy, got shape {K.shape}")
    if K[0, 0] <= 0 or K[1, 1] <= 0:
        raise DatasetError(path, f"intrinsics have a non-positive focal length (fx={K[0, 0]}, fy={K[1, 1]})")
    if not np.allclose(K[2], [0, 0, 1]) or K[1, 0] != 0:
        raise DatasetError(path, "intrinsics are not a pinhole matrix [[fx,s,cx],[0,fy,cy],[0,0,1]]")
    return K


def make_frame(
    root: Path,
    color_path: Path,
    K: np.ndarray,
    depth_path: Path | None = None,
    cam_from_world: np.ndarray | None = None,
    depth_scale: float = 0.001,
    depth_K: np.ndarray | None = None,
) -> Frame:
    """A Frame whose metadata is checked: files exist, headers read, depth size agrees with colour.

    The name is the colour path relative to ``root`` with '/' separators; one that pairs files and stores
    cannot hold (naming.name_problem) skips the frame before any decoder sees its path.
    """
    name = frame_name(root, color_path)
    size = io.read_image_size(color_path)
    if depth_path is not None:
        depth_size = io.read_image_size(io.require_file(depth_path, "depth file"))
        problem = io.depth_size_problem(size, depth_size)
        if problem:
            raise DatasetError(depth_path, problem)
    return Frame(
        name=name,
        color_path=color_path,
        K=K,
        image_size=size,
        depth_path=depth_path,
        cam_from_world=cam_from_world,
        depth_scale=depth_scale,
        depth_K=depth_K,
    )


def frame_name(root: Path, color_path: Path) -> str:
    """The image name of ``color_path`` under ``root``, or a DatasetError (its path printable) if no pairs file or
    store can hold it: bytes that are not UTF-8 (OpenCV crashed on them), whitespace, control characters."""
    try:
        name = color_path.relative_to(root).as_posix()
    except ValueError:
        name = color_path.as_posix()
    problem = name_problem(name)
    if problem:
        raise DatasetError(Path(printable(str(color_path))), f"image name {problem}: rename the file")
    return name
