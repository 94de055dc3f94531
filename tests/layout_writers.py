"""Write a 7-Scenes-layout scene again in the other layouts, exactly as those datasets store files.

These build the small fixtures for the ScanNet, TUM RGB-D and manifest readers.
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import cv2
import numpy as np

from neurhal_loc.data import load_dataset
from neurhal_loc.geometry import invert_pose, rotmat_to_qvec, scale_intrinsics


def write_scannet(src: Path, out: Path, color_scale: int = 2, bad_pose_index: int | None = None) -> Path:
    """color/{i}.jpg at ``color_scale`` x the depth size, depth/{i}.png (mm), pose/{i}.txt (camera-to-world,
    -inf rows for ``bad_pose_index`` as ScanNet writes lost tracking), intrinsic/intrinsic_{color,depth}.txt (4x4)."""
    ds = load_dataset(src)
    for d in ("color", "depth", "pose", "intrinsic"):
        (out / d).mkdir(parents=True, exist_ok=True)
    w, h = ds.frames[0].image_size
    big = (w * color_scale, h * color_scale)
    for i, f in enumerate(ds.frames):
        color = cv2.resize(cv2.imread(str(f.color_path)), big, interpolation=cv2.INTER_LINEAR)
        cv2.imwrite(str(out / "color" / f"{i}.jpg"), color, [cv2.IMWRITE_JPEG_QUALITY, 95])
        shutil.copy(f.depth_path, out / "depth" / f"{i}.png")
        c2w = invert_pose(f.cam_from_world)
        if i == bad_pose_index:
            c2w = np.full((4, 4), -np.inf)
        np.savetxt(out / "pose" / f"{i}.txt", c2w)
    K4 = np.eye(4)
    K4[:3, :3] = scale_intrinsics(ds.frames[0].K, (w, h), big)
    np.savetxt(out / "intrinsic" / "intrinsic_color.txt", K4)
    K4d = np.eye(4)
    K4d[:3, :3] = ds.frames[0].K
    np.savetxt(out / "intrinsic" / "intrinsic_depth.txt", K4d)
    return out


def write_tum(src: Path, out: Path) -> Path:
    """rgb/ and depth/ PNGs named by timestamp, rgb.txt, depth.txt (depth 5000 per metre, offset by 5 ms),
    groundtruth.txt (t tx ty tz qx qy qz qw camera-to-world, at twice the frame rate)."""
    ds = load_dataset(src)
    (out / "rgb").mkdir(parents=True, exist_ok=True)
    (out / "depth").mkdir(parents=True, exist_ok=True)
    rgb_lines = ["# color images", "# file: 'fixture'", "# timestamp filename"]
    depth_lines = ["# depth maps", "# file: 'fixture'", "# timestamp filename"]
    gt_lines = ["# ground truth trajectory", "# timestamp tx ty tz qx qy qz qw"]
    for i, f in enumerate(ds.frames):
        t = 1000.0 + 0.1 * i
        shutil.copy(f.color_path, out / "rgb" / f"{t:.6f}.png")
        depth = f.load_depth()
        raw = np.where(np.isfinite(depth), np.rint(depth * 5000), 0).astype(np.uint16)
        cv2.imwrite(str(out / "depth" / f"{t + 0.005:.6f}.png"), raw)
        rgb_lines.append(f"{t:.6f} rgb/{t:.6f}.png")
        depth_lines.append(f"{t + 0.005:.6f} depth/{t + 0.005:.6f}.png")
        c2w = invert_pose(f.cam_from_world)
        qw, qx, qy, qz = rotmat_to_qvec(c2w[:3, :3])
        tx, ty, tz = c2w[:3, 3]
        for dt in (-0.05, 0.0):  # an extra, earlier pose between frames
            gt_lines.append(f"{t + dt:.4f} {tx:.6f} {ty:.6f} {tz:.6f} {qx:.8f} {qy:.8f} {qz:.8f} {qw:.8f}")
    (out / "rgb.txt").write_text("\n".join(rgb_lines) + "\n")
    (out / "depth.txt").write_text("\n".join(depth_lines) + "\n")
    (out / "groundtruth.txt").write_text("\n".join(gt_lines) + "\n")
    return out


def write_manifest_json(src: Path, out: Path) -> Path:
    """manifest.json with paths relative to it, K as fx fy cx cy, camera-to-world poses."""
    ds = load_dataset(src)
    out.mkdir(parents=True, exist_ok=True)
    frames = []
    for f in ds.frames:
        frames.append(
            {
                "color": str(f.color_path),
                "depth": str(f.depth_path),
                "K": [f.K[0, 0], f.K[1, 1], f.K[0, 2], f.K[1, 2]],
                "pose": invert_pose(f.cam_from_world).tolist(),
            }
        )
    doc = {"depth_scale": 0.001, "pose_convention": "world_from_cam", "frames": frames}
    (out / "manifest.json").write_text(json.dumps(doc))
    return out


def write_manifest_text(src: Path, out: Path, with_pose: bool = True) -> Path:
    """manifest.txt: color depth fx fy cx cy depth_scale [qw qx qy qz tx ty tz] (cam_from_world)."""
    ds = load_dataset(src)
    out.mkdir(parents=True, exist_ok=True)
    lines = ["# color depth fx fy cx cy depth_scale qw qx qy qz tx ty tz"]
    for f in ds.frames:
        fields = [str(f.color_path), str(f.depth_path), *(f"{v:.10g}" for v in (f.K[0, 0], f.K[1, 1], f.K[0, 2], f.K[1, 2])), "0.001"]
        if with_pose:
            fields += [f"{v:.12g}" for v in (*rotmat_to_qvec(f.cam_from_world[:3, :3]), *f.cam_from_world[:3, 3])]
        lines.append(" ".join(fields))
    (out / "manifest.txt").write_text("\n".join(lines) + "\n")
    return out
