"""Readers for the RGB-D dataset layouts, and the detection of which one a folder holds.

Every reader returns a Dataset of frames in ``cam_from_world`` convention (layouts that store
camera-to-world are inverted here), depth in metres, K for the colour image. Fatal problems
(no intrinsics, no frames) raise DatasetError; a bad frame is skipped and kept in ``problems``.
See datasets/README.md for the layouts on disk.
"""

from __future__ import annotations

import json
import re
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import numpy as np

from ..errors import DatasetError
from ..geometry import intrinsics_matrix, invert_pose, make_pose, qvec_to_rotmat
from . import io
from .dataset import Dataset, collect_frames, frames_of_one_size
from .frame import checked_intrinsics, checked_pose, make_frame

# TUM RGB-D's default calibration of the colour camera (OpenCV pixel-centre convention).
TUM_DEFAULT_INTRINSICS = (525.0, 525.0, 319.5, 239.5)
TUM_DEPTH_SCALE = 1.0 / 5000.0
TUM_MAX_TIME_DIFFERENCE = 0.02  # seconds, as TUM's associate.py
MM = 0.001


def _override_or(intrinsics, path: Path, read: Callable[[], np.ndarray]) -> np.ndarray:
    return checked_intrinsics(intrinsics, path) if intrinsics is not None else checked_intrinsics(read(), path)


def _pose_from_c2w_file(path: Path) -> np.ndarray:
    """cam_from_world from a 4x4 camera-to-world text file."""
    return invert_pose(checked_pose(io.read_matrix(path, (4, 4), "pose file"), path))


# ---------------------------------------------------------------------------------------------
# 7-Scenes / SUN3D


SEVENSCENES_COLOR = re.compile(r"^frame-(\d+)\.color\.(png|jpg)$")
# 7-Scenes ships no intrinsics file. Its Kinect's colour camera is about 525 px, its depth camera 585 px, both
# centred on 640x480 frames, and its depth maps are not registered to colour: read with 585 as the colour K,
# XFeat+LO-RANSAC's recall at (0.25 m, 5 deg) was 67.1%; with 525 and registered depth, 83.6% (issue 32).
SEVENSCENES_SIZE = (640, 480)
SEVENSCENES_COLOR_INTRINSICS = (525.0, 525.0, 320.0, 240.0)
SEVENSCENES_DEPTH_INTRINSICS = (585.0, 585.0, 320.0, 240.0)
SEVENSCENES_DEFAULT_CAMERA = ("7-Scenes' Kinect (no camera-intrinsics.txt): colour fx = fy = 525, cx = 320, cy = 240; "
                              "each depth map (fx = fy = 585) registered to it on load")
REGISTERED = "depth maps read as registered to colour"


@dataclass(frozen=True)
class _Camera:
    K: np.ndarray
    depth_K: np.ndarray | None  # the depth camera, whose maps are registered to the colour one on load
    description: str
    source: str  # where K comes from: frames of one source share it, so they must share one size


def _find_upwards(folder: Path, root: Path, filename: str) -> Path | None:
    """``filename`` in ``folder`` or any parent up to ``root``."""
    for d in [folder, *folder.parents]:
        if (d / filename).is_file():
            return d / filename
        if d == root:
            break
    return None


def read_sevenscenes(root: Path, intrinsics=None) -> Dataset:
    """frame-XXXXXX.color.{png,jpg} / .depth.png / .pose.txt (camera-to-world), camera-intrinsics.txt,
    at the root or in nested sequence folders (seq-01/, fragment-1-rgbd-frames/). Without that file (7-Scenes
    itself) 640x480 frames take 7-Scenes' cameras: colour K 525 and depth registered from the 585 camera;
    ``intrinsics`` or camera-intrinsics.txt give the colour K, and the depth is then read as registered."""
    colors = sorted(p for p in root.rglob("frame-*.color.*") if SEVENSCENES_COLOR.match(p.name))
    if not colors:
        raise DatasetError(root, "no frame-XXXXXX.color.png/jpg files found (7-Scenes layout)")
    cameras: dict[Path, _Camera] = {}

    def build(color: Path):
        if color.parent not in cameras:
            cameras[color.parent] = _sevenscenes_camera(color.parent, root, intrinsics)
        camera = cameras[color.parent]
        stem = color.name.split(".color.")[0]
        frame = make_frame(
            root,
            color,
            camera.K,
            depth_path=color.with_name(f"{stem}.depth.png"),
            cam_from_world=_pose_from_c2w_file(color.with_name(f"{stem}.pose.txt")),
            depth_scale=MM,
            depth_K=camera.depth_K,
        )
        if camera.depth_K is not None and frame.image_size != SEVENSCENES_SIZE:  # the default cameras' size only
            w, h = frame.image_size
            raise DatasetError(color.parent / "camera-intrinsics.txt", f"missing intrinsics; frames of {w}x{h} are not "
                               "7-Scenes' 640x480, whose cameras are the default: give them, e.g. neurhal-loc "
                               "--intrinsics FX,FY,CX,CY COMMAND ..., or intrinsics=(fx, fy, cx, cy) to load_dataset")
        return frame

    frames, problems = collect_frames(colors, build)
    by_source: dict[str, list] = {}  # one camera-intrinsics.txt may serve several folders below it
    for f in frames:
        by_source.setdefault(cameras[f.color_path.parent].source, []).append(f)
    frames = [f for source, group in by_source.items() for f in frames_of_one_size(group, problems, source)]
    camera = "; ".join(dict.fromkeys(cameras[f.color_path.parent].description for f in frames))
    return Dataset(root, "7scenes", frames, problems, camera)


def _sevenscenes_camera(folder: Path, root: Path, intrinsics) -> _Camera:
    """The colour camera of the frames in ``folder``, and the depth camera where depth must be registered."""
    path = _find_upwards(folder, root, "camera-intrinsics.txt")
    if intrinsics is not None:
        K = checked_intrinsics(intrinsics, path or folder)
        return _Camera(K, None, f"intrinsics given (fx {K[0, 0]:g}, fy {K[1, 1]:g}, cx {K[0, 2]:g}, cy {K[1, 2]:g}); "
                                f"{REGISTERED}", "--intrinsics")
    if path is not None:
        K = checked_intrinsics(io.read_matrix(path, (3, 3), "intrinsics file"), path)
        return _Camera(K, None, f"camera-intrinsics.txt; {REGISTERED}", str(path))
    return _Camera(intrinsics_matrix(*SEVENSCENES_COLOR_INTRINSICS), intrinsics_matrix(*SEVENSCENES_DEPTH_INTRINSICS),
                   SEVENSCENES_DEFAULT_CAMERA, "7-Scenes' default cameras")


# ---------------------------------------------------------------------------------------------
# ScanNet (python exporter)


def _numeric_stem(p: Path) -> tuple[int, str]:
    return (int(p.stem), p.stem) if p.stem.isdigit() else (1 << 62, p.stem)


def read_scannet(root: Path, intrinsics=None) -> Dataset:
    """color/{i}.jpg, depth/{i}.png (mm, often another resolution), pose/{i}.txt (camera-to-world,
    -inf where tracking was lost), intrinsic/intrinsic_color.txt (4x4)."""
    colors = sorted((p for p in (root / "color").glob("*") if p.suffix.lower() in (".jpg", ".png")), key=_numeric_stem)
    if not colors:
        raise DatasetError(root / "color", "no colour images found (ScanNet layout)")
    K_path = root / "intrinsic" / "intrinsic_color.txt"
    K = _override_or(intrinsics, K_path, lambda: io.read_matrix(K_path, (4, 4), "intrinsics file"))

    def build(color: Path):
        pose_path = root / "pose" / f"{color.stem}.txt"
        return make_frame(
            root,
            color,
            K,
            depth_path=root / "depth" / f"{color.stem}.png",
            cam_from_world=_pose_from_c2w_file(pose_path),
            depth_scale=MM,
        )

    frames, problems = collect_frames(colors, build)
    frames = frames_of_one_size(frames, problems, "--intrinsics" if intrinsics is not None else str(K_path))
    return Dataset(root, "scannet", frames, problems)


# ---------------------------------------------------------------------------------------------
# TUM RGB-D


def _read_tum_list(path: Path, min_columns: int) -> list[tuple[float, list[str]]]:
    """Lines 'timestamp value...' of a TUM list file, comments skipped."""
    io.require_file(path, "TUM list file")
    rows = []
    for lineno, line in enumerate(io.read_text(path).splitlines(), 1):
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        parts = line.split()
        try:
            if len(parts) < min_columns:
                raise ValueError
            rows.append((float(parts[0]), parts[1:]))
        except ValueError:
            raise DatasetError(path, f"line {lineno} is malformed: {line!r}") from None
    return rows


def _nearest(times: np.ndarray, t: float) -> int | None:
    if times.size == 0:
        return None
    i = int(np.argmin(np.abs(times - t)))
    return i if abs(times[i] - t) <= TUM_MAX_TIME_DIFFERENCE else None


def read_tum(root: Path, intrinsics=None) -> Dataset:
    """rgb.txt, depth.txt, groundtruth.txt (t tx ty tz qx qy qz qw, camera-to-world), depth / 5000;
    colour, depth and pose associated by nearest timestamps within 0.02 s."""
    rgb = _read_tum_list(root / "rgb.txt", 2)
    depth = _read_tum_list(root / "depth.txt", 2)
    gt = _read_tum_list(root / "groundtruth.txt", 8)
    depth_times = np.array([t for t, _ in depth])
    gt_times = np.array([t for t, _ in gt])
    K = checked_intrinsics(intrinsics if intrinsics is not None else TUM_DEFAULT_INTRINSICS, root / "rgb.txt")

    def build(row):
        t, (color_rel, *_) = row
        color = root / color_rel
        i_depth, i_gt = _nearest(depth_times, t), _nearest(gt_times, t)
        if i_depth is None:
            raise DatasetError(color, f"no depth image within {TUM_MAX_TIME_DIFFERENCE} s in depth.txt")
        if i_gt is None:
            raise DatasetError(color, f"no ground-truth pose within {TUM_MAX_TIME_DIFFERENCE} s in groundtruth.txt")
        try:
            tx, ty, tz, qx, qy, qz, qw = map(float, gt[i_gt][1][:7])
        except ValueError:
            raise DatasetError(root / "groundtruth.txt", f"pose at t={gt_times[i_gt]} is not numeric") from None
        if not np.all(np.isfinite([tx, ty, tz, qx, qy, qz, qw])) or np.linalg.norm([qw, qx, qy, qz]) < 1e-9:
            raise DatasetError(root / "groundtruth.txt", f"pose at t={gt_times[i_gt]} contains inf, NaN or a zero quaternion")
        world_from_cam = make_pose(qvec_to_rotmat([qw, qx, qy, qz]), [tx, ty, tz])
        return make_frame(
            root,
            color,
            K,
            depth_path=root / depth[i_depth][1][0],
            cam_from_world=invert_pose(world_from_cam),
            depth_scale=TUM_DEPTH_SCALE,
        )

    frames, problems = collect_frames(rgb, build)
    frames = frames_of_one_size(frames, problems, "--intrinsics" if intrinsics is not None else "TUM's default intrinsics")
    return Dataset(root, "tum", frames, problems)


# ---------------------------------------------------------------------------------------------
# DeepVideoMVS


def read_dvmvs(root: Path, intrinsics=None) -> Dataset:
    """images/, depth/ (same names, uint16 mm), poses.txt (one camera-to-world 4x4 per line in the
    sorted order of images/), K.txt."""
    colors = sorted(p for p in (root / "images").glob("*") if p.suffix.lower() in (".png", ".jpg", ".jpeg"))
    if not colors:
        raise DatasetError(root / "images", "no images found (DeepVideoMVS layout)")
    K_path = root / "K.txt"
    K = _override_or(intrinsics, K_path, lambda: io.read_matrix(K_path, (3, 3), "intrinsics file"))
    poses_path = io.require_file(root / "poses.txt", "poses file")
    lines = [line for line in io.read_text(poses_path).splitlines() if line.strip()]
    if len(lines) != len(colors):
        raise DatasetError(poses_path, f"has {len(lines)} poses for {len(colors)} images in images/ (one line per image expected)")

    def build(item):
        color, (lineno, line) = item
        try:
            c2w = np.array([float(v) for v in line.split()]).reshape(4, 4)
        except ValueError:
            raise DatasetError(poses_path, f"line {lineno} is not 16 numbers") from None
        try:
            pose = invert_pose(checked_pose(c2w, poses_path))
        except DatasetError as err:
            raise DatasetError(poses_path, f"line {lineno} ({color.name}): {err.problem}") from None
        return make_frame(root, color, K, depth_path=root / "depth" / color.name, cam_from_world=pose, depth_scale=MM)

    frames, problems = collect_frames(list(zip(colors, enumerate(lines, 1))), build)
    frames = frames_of_one_size(frames, problems, "--intrinsics" if intrinsics is not None else str(K_path))
    return Dataset(root, "dvmvs", frames, problems)


# ---------------------------------------------------------------------------------------------
# Manifest (JSON or text), for any other source


MANIFEST_NAMES = ("manifest.json", "manifest.txt")


def _manifest_path(root: Path) -> Path:
    if root.is_file():
        return root
    for name in MANIFEST_NAMES:
        if (root / name).is_file():
            return root / name
    raise DatasetError(root, f"no {' or '.join(MANIFEST_NAMES)} found")


def read_manifest(root: Path, intrinsics=None) -> Dataset:
    """A JSON or text manifest with explicit paths, K, pose and depth scale per frame (datasets/README.md)."""
    path = _manifest_path(root)
    base = path.parent
    if path.suffix == ".json":
        items = _manifest_json_items(path)
    else:
        items = _manifest_text_items(path)

    def build(item):
        lineno, entry = item
        where = f"entry {lineno}"
        color = base / entry["color"]
        depth = base / entry["depth"] if entry.get("depth") else None
        K = checked_intrinsics(intrinsics if intrinsics is not None else entry.get("K", ()), path)
        pose = None
        if entry.get("pose") is not None:
            try:
                pose = checked_pose(np.asarray(entry["pose"], dtype=np.float64), path)
            except (DatasetError, ValueError) as err:
                raise DatasetError(path, f"{where} ({entry['color']}): {getattr(err, 'problem', err)}") from None
            if entry.get("pose_convention", "cam_from_world") == "world_from_cam":
                pose = invert_pose(pose)
        return make_frame(base, color, K, depth_path=depth, cam_from_world=pose, depth_scale=float(entry.get("depth_scale", MM)))

    frames, problems = collect_frames(items, build)
    return Dataset(base, "manifest", frames, problems)


def _manifest_json_items(path: Path) -> list[tuple[int, dict]]:
    try:
        doc = json.loads(io.read_text(path))
    except json.JSONDecodeError as exc:
        raise DatasetError(path, f"invalid JSON ({exc})") from None
    if not isinstance(doc, dict) or not isinstance(doc.get("frames"), list):
        raise DatasetError(path, 'expected an object with a "frames" list')
    defaults = {k: doc[k] for k in ("depth_scale", "K", "pose_convention") if k in doc}
    items = []
    for i, entry in enumerate(doc["frames"], 1):
        if not isinstance(entry, dict) or "color" not in entry:
            raise DatasetError(path, f'frame {i} has no "color" path')
        items.append((i, {**defaults, **entry}))
    return items


def _manifest_text_items(path: Path) -> list[tuple[int, dict]]:
    """color depth|- fx fy cx cy depth_scale [qw qx qy qz tx ty tz] (cam_from_world, COLMAP order)."""
    items = []
    for lineno, line in enumerate(io.read_text(path).splitlines(), 1):
        parts = line.split()
        if not parts or parts[0].startswith("#"):
            continue
        if len(parts) not in (7, 14):
            raise DatasetError(path, f"line {lineno} has {len(parts)} fields, expected 7 (no pose) or 14")
        try:
            numbers = [float(v) for v in parts[2:]]
        except ValueError:
            raise DatasetError(path, f"line {lineno} has a non-numeric field: {line!r}") from None
        entry = {
            "color": parts[0],
            "depth": None if parts[1] == "-" else parts[1],
            "K": numbers[:4],
            "depth_scale": numbers[4],
        }
        if len(numbers) == 12:
            entry["pose"] = make_pose(qvec_to_rotmat(numbers[5:9]), numbers[9:12])
        items.append((lineno, entry))
    return items


# ---------------------------------------------------------------------------------------------
# Registry and detection


READERS: dict[str, Callable[..., Dataset]] = {
    "7scenes": read_sevenscenes,
    "scannet": read_scannet,
    "tum": read_tum,
    "dvmvs": read_dvmvs,
    "manifest": read_manifest,
}


def detect_layout(root: Path) -> str:
    """Name of the layout a folder holds; DatasetError if none is recognised."""
    root = Path(root)
    if not root.exists():
        raise DatasetError(root, "dataset folder does not exist")
    if root.is_file() or any((root / n).is_file() for n in MANIFEST_NAMES):
        return "manifest"
    if (root / "color").is_dir() and (root / "pose").is_dir():
        return "scannet"
    if (root / "rgb.txt").is_file() and (root / "depth.txt").is_file():
        return "tum"
    if (root / "images").is_dir() and (root / "poses.txt").is_file():
        return "dvmvs"
    if next(root.rglob("frame-*.color.*"), None) is not None:
        return "7scenes"
    raise DatasetError(
        root,
        "no known dataset layout (7-Scenes/SUN3D, ScanNet, TUM RGB-D, DeepVideoMVS, manifest); see datasets/README.md",
    )


def load_dataset(root: str | Path, layout: str | None = None, intrinsics=None) -> Dataset:
    """Read a dataset, detecting its layout unless one is named; ``intrinsics`` (fx, fy, cx, cy or 3x3)
    overrides the layout's own."""
    root = Path(root)
    layout = layout or detect_layout(root)
    if layout not in READERS:
        raise DatasetError(root, f"unknown layout {layout!r}; known: {', '.join(READERS)}")
    dataset = READERS[layout](root, intrinsics=intrinsics)
    dataset.raise_if_empty()
    dataset.log_problems()
    return dataset
