"""Query images without depth or pose: a folder of images and an hloc-style intrinsics list.

The list holds one image per line, ``name MODEL width height params...`` with COLMAP camera
models. COLMAP puts the first pixel centre at 0.5, so cx and cy are shifted by -0.5 here into
the project's OpenCV convention.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ..errors import DatasetError
from ..geometry import intrinsics_matrix
from . import io
from .dataset import Dataset, collect_frames, require_distinct_names
from .frame import checked_intrinsics, make_frame

# params layout per COLMAP model: (number of params, index of the distortion params)
CAMERA_MODELS = {
    "SIMPLE_PINHOLE": 3,
    "PINHOLE": 4,
    "SIMPLE_RADIAL": 4,
    "RADIAL": 5,
    "OPENCV": 8,
}


def parse_camera(model: str, params: list[float], where: Path) -> np.ndarray:
    """OpenCV-convention K from COLMAP camera params; distortion must be zero."""
    if model not in CAMERA_MODELS:
        raise DatasetError(where, f"camera model {model} is not supported (use one of {', '.join(CAMERA_MODELS)})")
    if len(params) != CAMERA_MODELS[model]:
        raise DatasetError(where, f"camera model {model} takes {CAMERA_MODELS[model]} params, got {len(params)}")
    if model in ("SIMPLE_PINHOLE", "SIMPLE_RADIAL", "RADIAL"):
        f, cx, cy, *dist = params
        fx = fy = f
    else:
        fx, fy, cx, cy, *dist = params
    if any(abs(d) > 1e-9 for d in dist):
        raise DatasetError(where, f"{model} camera has non-zero distortion {dist}: undistort the images first")
    return checked_intrinsics(intrinsics_matrix(fx, fy, cx - 0.5, cy - 0.5), where)


def read_query_list(path: Path) -> dict[str, tuple[np.ndarray, tuple[int, int]]]:
    """name -> (K, (width, height)) from an hloc-style query list with intrinsics."""
    io.require_file(path, "query intrinsics list")
    cameras = {}
    for lineno, line in enumerate(io.read_text(path).splitlines(), 1):
        parts = line.split()
        if not parts or parts[0].startswith("#"):
            continue
        if len(parts) < 4:
            raise DatasetError(path, f"line {lineno} is not 'name MODEL width height params...': {line!r}")
        name, model = parts[0], parts[1]
        try:
            width, height = int(parts[2]), int(parts[3])
            params = [float(v) for v in parts[4:]]
        except ValueError:
            raise DatasetError(path, f"line {lineno} has a non-numeric size or parameter: {line!r}") from None
        try:
            cameras[name] = (parse_camera(model, params, path), (width, height))
        except DatasetError as err:
            raise DatasetError(path, f"line {lineno} ({name}): {err.problem}") from None
    if not cameras:
        raise DatasetError(path, "query list is empty")
    return cameras


def load_queries(images_root: str | Path, intrinsics_list: str | Path) -> Dataset:
    """Query frames (no depth, no pose) for the images named in ``intrinsics_list`` under ``images_root``.

    An image whose size differs from the one in the list is a problem (its K would be wrong).
    """
    images_root, intrinsics_list = Path(images_root), Path(intrinsics_list)
    cameras = read_query_list(intrinsics_list)

    def build(item):
        name, (K, listed_size) = item
        frame = make_frame(images_root, images_root / name, K)
        if tuple(frame.image_size) != listed_size:
            w, h = frame.image_size
            raise DatasetError(
                frame.color_path, f"image is {w}x{h} but {intrinsics_list.name} gives {listed_size[0]}x{listed_size[1]}"
            )
        return frame

    frames, problems = collect_frames(list(cameras.items()), build)
    dataset = Dataset(images_root, "queries", frames, problems)
    dataset.raise_if_empty()
    dataset.log_problems()
    return dataset


def load_references_and_queries(dataset: Path | None, references: Path | None, queries: Path | None,
                                query_intrinsics: Path | None = None, layout: str | None = None,
                                intrinsics=None) -> tuple[Dataset, Dataset]:
    """(references, queries): one RGB-D ``dataset`` holding both, or a reference dataset and queries (a
    dataset, or a folder of images with an hloc-style ``query_intrinsics`` list)."""
    from ..errors import UsageError
    from .layouts import load_dataset

    if dataset is not None:
        if references or queries:
            raise UsageError("use either --dataset or --references/--queries")
        both = load_dataset(dataset, layout, intrinsics)
        return both, both
    if references is None or queries is None:
        raise UsageError("give --dataset, or both --references and --queries")
    reference_set = load_dataset(references, layout, intrinsics)
    query_set = load_queries(queries, query_intrinsics) if query_intrinsics else load_dataset(queries, layout, intrinsics)
    require_distinct_names(reference_set, query_set)
    return reference_set, query_set
