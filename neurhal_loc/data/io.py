"""Reading the files of RGB-D datasets: images, depth maps, small matrices. Every failure is a DatasetError."""

from __future__ import annotations

import logging
import warnings
from pathlib import Path

import cv2
import numpy as np
from PIL import Image

from ..errors import DatasetError
from ..geometry import Size

logger = logging.getLogger(__name__)

# Depth values that mean "no measurement" in uint16 depth PNGs (Kinect-style sensors use both).
INVALID_DEPTH_VALUES = (0, 65535)


def require_file(path: Path, what: str) -> Path:
    if not path.is_file():
        raise DatasetError(path, f"missing {what}")
    return path


def read_bytes(path: Path) -> bytes:
    """A file's bytes, or a DatasetError naming it when it cannot be read (no permission, an I/O error)."""
    try:
        return path.read_bytes()
    except OSError as exc:
        raise DatasetError(path, f"cannot be read ({exc.strerror or exc})") from None


def read_text(path: Path) -> str:
    """A list file's text (rgb.txt, a manifest, a query or name list): UTF-8, an editor's byte-order mark dropped,
    bytes that are not UTF-8 kept as surrogates, so that a name holding them skips its own frame with the reason
    (frame.frame_name) instead of a UnicodeDecodeError for the whole file."""
    return read_bytes(path).decode("utf-8-sig", "surrogateescape")


def read_image_size(path: Path) -> Size:
    """(width, height) from the file header, without decoding the pixels."""
    require_file(path, "image file")
    try:
        with Image.open(path) as im:
            return im.size
    except Exception as exc:  # PIL raises many types for bad headers
        raise DatasetError(path, f"unreadable image ({type(exc).__name__}: {exc})") from None


def _decode(data: bytes, flags: int) -> np.ndarray | None:
    """An image decoded from its bytes (None if it is not one): OpenCV is never given a path, since one of bytes
    that are not UTF-8 crashed it (issue 32), and an empty buffer is an assertion error there, not None."""
    return cv2.imdecode(np.frombuffer(data, np.uint8), flags) if data else None


def read_color(path: Path, size: Size | None = None) -> np.ndarray:
    """RGB uint8 image (H, W, 3), resized (area interpolation) to ``size`` if given."""
    require_file(path, "image file")
    data = read_bytes(path)
    with warnings.catch_warnings():
        # As stored, never turned by an EXIF orientation: the header's size (read_image_size) and the intrinsics
        # describe the stored raster; a decoder that turns it gives the network a squashed image.
        image = _decode(data, cv2.IMREAD_COLOR | cv2.IMREAD_IGNORE_ORIENTATION)
    if image is None:
        raise DatasetError(path, "unreadable image (corrupt, truncated or not an image)")
    if data[:2] == b"\xff\xd8" and not _jpeg_is_whole(data):
        # libjpeg decodes a truncated JPEG with grey rows and only a warning on stderr
        raise DatasetError(path, "truncated JPEG (its data ends before the end-of-image marker)")
    if data[:2] == b"\xff\xd8":
        _warn_of_orientation(path, data)
    image = cv2.cvtColor(image, cv2.COLOR_BGR2RGB)
    if size is not None and (image.shape[1], image.shape[0]) != tuple(size):
        image = cv2.resize(image, tuple(size), interpolation=cv2.INTER_AREA)
    return image


_CHECKED_ORIENTATION: set[Path] = set()  # files whose EXIF was read: each header parsed once per process
EXIF_ORIENTATION = 0x0112  # 1: as stored; 2-8: mirrored and/or turned


def _warn_of_orientation(path: Path, data: bytes) -> None:
    """A warning, once per file, that a JPEG's EXIF orientation is not applied."""
    import io

    if path in _CHECKED_ORIENTATION:
        return
    _CHECKED_ORIENTATION.add(path)
    try:
        with Image.open(io.BytesIO(data)) as im:
            orientation = im.getexif().get(EXIF_ORIENTATION, 1)
    except Exception:  # an unreadable EXIF block: nothing to say about it
        return
    if orientation not in (1, None):
        logger.warning("%s: EXIF orientation %s is not applied: the image is read as stored (%dx%d), and its "
                       "intrinsics must be those of the stored image", path, orientation, *im.size)


def _jpeg_is_whole(data: bytes) -> bool:
    """Whether a JPEG's entropy-coded data is complete: it ends with the end-of-image marker, or, when
    something follows the image (some cameras append data), PIL decodes it without running out."""
    if data.rstrip(b"\0\r\n ")[-2:] == b"\xff\xd9":
        return True
    import io

    try:
        with Image.open(io.BytesIO(data)) as im:
            im.load()
    except OSError:
        return False
    return True


def read_depth(path: Path, depth_scale: float, size: Size | None = None) -> np.ndarray:
    """Depth in metres (float32, NaN where invalid), resized (nearest) to ``size`` if given.

    uint16 PNGs hold ``value * depth_scale`` metres, with 0 and 65535 invalid; float32 images
    (TIFF/EXR) are taken as metres already.
    """
    require_file(path, "depth file")
    raw = _decode(read_bytes(path), cv2.IMREAD_UNCHANGED)
    if raw is None:
        raise DatasetError(path, "unreadable depth image (corrupt, truncated or not an image)")
    if raw.ndim != 2:
        raise DatasetError(path, f"depth image has {raw.shape[2]} channels, expected a single-channel uint16 image")
    if raw.dtype == np.uint16:
        depth = raw.astype(np.float32) * np.float32(depth_scale)
        depth[np.isin(raw, INVALID_DEPTH_VALUES)] = np.nan
    elif raw.dtype == np.float32:
        depth = raw.copy()
        depth[~np.isfinite(depth) | (depth <= 0)] = np.nan
    else:
        raise DatasetError(path, f"depth image is {raw.dtype}, expected uint16 (or float32 metres)")
    return depth if size is None else resize_depth(depth, size)


def resize_depth(depth: np.ndarray, size: Size) -> np.ndarray:
    """Nearest-neighbour resize, so that no depth is invented across discontinuities or holes."""
    if (depth.shape[1], depth.shape[0]) == tuple(size):
        return depth
    return cv2.resize(depth, tuple(size), interpolation=cv2.INTER_NEAREST)


def register_depth(depth: np.ndarray, K_depth: np.ndarray, K_color: np.ndarray, size: Size) -> np.ndarray:
    """A depth map from a camera at the colour camera's centre and axes but with other intrinsics, resampled to
    the colour camera at ``size`` (K_color is its K there): colour pixel p takes the depth at K_depth K_color^-1 p,
    at the nearest pixel (no depth invented across edges), NaN where that falls outside the depth image. For
    7-Scenes, colour pixel (u, v) reads depth pixel ((u - 320) 585/525 + 320, (v - 240) 585/525 + 240)."""
    w, h = size
    M = np.asarray(K_depth, np.float64) @ np.linalg.inv(K_color)  # upper triangular: no v term in the column
    u, v = np.meshgrid(np.arange(w, dtype=np.float64), np.arange(h, dtype=np.float64))
    cols = np.floor(M[0, 0] * u + M[0, 1] * v + M[0, 2] + 0.5).astype(np.intp)
    rows = np.floor(M[1, 1] * v + M[1, 2] + 0.5).astype(np.intp)
    inside = (cols >= 0) & (cols < depth.shape[1]) & (rows >= 0) & (rows < depth.shape[0])
    registered = np.full((h, w), np.nan, np.float32)
    registered[inside] = depth[rows[inside], cols[inside]]
    return registered


def read_matrix(path: Path, shape: tuple[int, int], what: str) -> np.ndarray:
    """A whitespace-separated matrix file; a flat file of the right length is reshaped."""
    text = read_text(require_file(path, what))
    try:
        values = np.loadtxt(text.splitlines(), dtype=np.float64, ndmin=1).reshape(-1)
    except ValueError as exc:
        raise DatasetError(path, f"{what} is not a whitespace-separated matrix ({exc})") from None
    if values.size != shape[0] * shape[1]:
        raise DatasetError(path, f"{what} has {values.size} numbers, expected {shape[0]}x{shape[1]}")
    return values.reshape(shape)


def depth_size_problem(color_size: Size, depth_size: Size, tol: float = 0.02) -> str | None:
    """Why a depth map cannot be the colour image resized, or None if its aspect agrees within ``tol``."""
    sx = depth_size[0] / color_size[0]
    sy = depth_size[1] / color_size[1]
    if abs(sx - sy) > tol * max(sx, sy):
        return (
            f"depth size {depth_size[0]}x{depth_size[1]} does not match colour size "
            f"{color_size[0]}x{color_size[1]} after scaling"
        )
    return None
