"""The readers on the real data in ../shared/data, and the reprojection check of their conventions."""

import numpy as np
import pytest

from neurhal_loc.data import load_dataset
from neurhal_loc.geometry import invert_pose, lift_depth_map, project, relative_pose, transform_points


def test_sun3d_fragments_through_the_7scenes_reader(sun3d_dir):
    ds = load_dataset(sun3d_dir)
    assert ds.layout == "7scenes" and len(ds) == 100 and not ds.problems
    names = ds.names
    assert sum(n.startswith("fragment-1-rgbd-frames/") for n in names) == 50
    frame = ds["fragment-1-rgbd-frames/frame-000935.color.png"]
    np.testing.assert_allclose(frame.K, [[570.342205, 0, 320], [0, 570.342205, 240], [0, 0, 1]])
    assert frame.image_size == (640, 480)
    c2w = np.loadtxt(sun3d_dir / "fragment-1-rgbd-frames" / "frame-000935.pose.txt")
    np.testing.assert_allclose(invert_pose(frame.cam_from_world), c2w, atol=1e-5)
    depth = frame.load_depth()
    assert depth.dtype == np.float32 and depth.shape == (480, 640)
    raw = np.asarray(__import__("cv2").imread(str(frame.depth_path), -1))
    assert np.isnan(depth[raw == 0]).all()
    assert 0.85 < np.nanmin(depth) and np.nanmax(depth) < 4.7  # fragment-1: 0.89-4.64 m per SOURCE.md


def test_hololens_through_the_dvmvs_reader(hololens_dir):
    ds = load_dataset(hololens_dir)
    assert ds.layout == "dvmvs" and len(ds) == 187 and not ds.problems
    frame = ds.frames[10]
    assert frame.name == sorted(p.name for p in (hololens_dir / "images").iterdir())[10].join(["images/", ""])
    np.testing.assert_allclose(frame.K[0, 0], 495.5678, atol=1e-3)
    np.testing.assert_allclose(frame.K[:2, 2], [269.5029, 169.1941], atol=1e-3)
    c2w = np.loadtxt(hololens_dir / "poses.txt")[10].reshape(4, 4)
    np.testing.assert_allclose(invert_pose(frame.cam_from_world), c2w, atol=1e-5)
    depth = frame.load_depth()
    assert depth.shape == (360, 540)
    assert 0.4 < np.nanmin(depth) and np.nanmax(depth) < 7.5 and 1.5 < np.nanmedian(depth) < 3.5


def depth_agreement(src, tgt, cam_from_world_src, cam_from_world_tgt, tol=0.05):
    """Share of source pixels that land in the target with a depth agreeing within ``tol``."""
    X = lift_depth_map(src.load_depth(), src.K).reshape(-1, 3)
    X = X[np.isfinite(X[:, 2])]
    X_t = transform_points(relative_pose(cam_from_world_tgt, cam_from_world_src), X)
    uv, z = project(X_t, tgt.K)
    depth_t = tgt.load_depth()
    w, h = tgt.image_size
    ix, iy = np.rint(uv[:, 0]), np.rint(uv[:, 1])
    inside = (z > 0) & (ix >= 0) & (ix < w) & (iy >= 0) & (iy < h)
    d = depth_t[iy[inside].astype(int), ix[inside].astype(int)]
    ok = np.isfinite(d)
    if ok.sum() < 100:
        return 0.0
    return float(np.mean(np.abs(d[ok] - z[inside][ok]) < tol * z[inside][ok]))


@pytest.mark.parametrize("gap", [2, 3])
def test_reprojection_agrees_with_depth_and_fails_with_inverted_pose(hololens_dir, gap):
    ds = load_dataset(hololens_dir)
    for i in (20, 90, 150):
        a, b = ds.frames[i], ds.frames[i + gap]
        right = depth_agreement(a, b, a.cam_from_world, b.cam_from_world)
        wrong = depth_agreement(a, b, invert_pose(a.cam_from_world), invert_pose(b.cam_from_world))
        assert right > 0.85, (i, right)
        assert wrong < 0.5 * right, (i, wrong)


def test_reprojection_on_sun3d(sun3d_dir):
    ds = load_dataset(sun3d_dir)
    a = ds["fragment-2-rgbd-frames/frame-003160.color.png"]
    b = ds["fragment-2-rgbd-frames/frame-003185.color.png"]
    assert depth_agreement(a, b, a.cam_from_world, b.cam_from_world) > 0.85
    assert depth_agreement(a, b, invert_pose(a.cam_from_world), invert_pose(b.cam_from_world)) < 0.5
