"""7-Scenes read with its own cameras (issue 32 item 8). Frames rendered as its Kinect takes them, depth by the
585 px depth camera and colour by the 525 px colour camera on the same centre, come out of the 7-Scenes layout
with the colour K and each depth map registered to it: the depth at a colour pixel is the true depth there,
and warping colour pixels into another frame as dataset check-poses does lands where the scene projects them."""

import dataclasses
import json

import cv2
import numpy as np
import pytest
from click.testing import CliRunner

from neurhal_loc.cli import main
from neurhal_loc.data import load_dataset
from neurhal_loc.data.synthetic import SceneConfig, SyntheticScene
from neurhal_loc.geometry import intrinsics_matrix, invert_pose, relative_pose, warp
from neurhal_loc.pose_check import agreeing_matches

COLOR_K = intrinsics_matrix(525.0, 525.0, 320.0, 240.0)
DEPTH_K = intrinsics_matrix(585.0, 585.0, 320.0, 240.0)
FRAMES = (0, 1)


@pytest.fixture(scope="module")
def kinect(tmp_path_factory):
    """(folder in the 7-Scenes layout without an intrinsics file, the scene seen by the colour camera)."""
    base = SyntheticScene.generate(seed=5, config=SceneConfig(frames=16, width=640, height=480, supersample=1))
    colour, depth_camera = dataclasses.replace(base, K=COLOR_K), dataclasses.replace(base, K=DEPTH_K)
    folder = tmp_path_factory.mktemp("kinect") / "chess" / "seq-01"
    folder.mkdir(parents=True)
    for i in FRAMES:
        stem, pose = folder / f"frame-{i:06d}", base.poses[i]
        cv2.imwrite(f"{stem}.color.png", cv2.cvtColor(colour.render_color(pose), cv2.COLOR_RGB2BGR))
        cv2.imwrite(f"{stem}.depth.png", np.rint(depth_camera.render_depth(pose) * 1000).astype(np.uint16))
        np.savetxt(f"{stem}.pose.txt", invert_pose(pose))
    return folder.parent, colour


def test_the_colour_camera_is_the_default_and_depth_is_registered_to_it(kinect):
    root, colour = kinect
    frame = load_dataset(root).frames[0]
    np.testing.assert_array_equal(frame.K, COLOR_K)
    depth, truth = frame.load_depth(), colour.render_depth(colour.poses[FRAMES[0]])
    raw = cv2.imread(str(frame.depth_path), cv2.IMREAD_UNCHANGED) / 1000.0
    for u, v in [(40, 30), (320, 240), (600, 450), (111, 397)]:  # the formula, nearest pixel
        x, y = (u - 320) * 585 / 525 + 320, (v - 240) * 585 / 525 + 240
        assert depth[v, u] == pytest.approx(raw[int(np.floor(y + 0.5)), int(np.floor(x + 0.5))], abs=1e-6)
    # the colour camera sees wider: no depth where the depth camera does not reach (|u - 320| > 287 px)
    assert np.isnan(depth[:, :32]).all() and np.isnan(depth[:, -32:]).all() and np.isnan(depth[:24]).all()
    assert np.isfinite(depth[26:-26, 35:-35]).all()
    inside = np.isfinite(depth)
    error = np.abs(depth[inside] - truth[inside]) / truth[inside]
    assert np.median(error) < 1e-3  # millimetre PNGs, and the nearest depth pixel's ray is up to half a pixel off
    assert np.mean(error < 0.01) > 0.99  # all but the pixels on a depth edge, which nearest sampling moves by < 1 px


def _checked_share(dataset, colour) -> float:
    """check-poses' share of reference pixels whose depth + pose warp lands within 1 px of where the scene
    itself projects them in the query."""
    reference, query = dataset.frames
    depth, truth = reference.load_depth(), colour.render_depth(colour.poses[FRAMES[0]])
    v, u = np.mgrid[30:450:12, 40:600:12]
    points = np.stack([u.ravel(), v.ravel()], 1).astype(np.float64)
    points = points[np.isfinite(depth[v.ravel(), u.ravel()])]
    T = relative_pose(colour.poses[FRAMES[1]], colour.poses[FRAMES[0]])
    true_points, z = warp(points, truth[points[:, 1].astype(int), points[:, 0].astype(int)], COLOR_K, COLOR_K, T)
    ahead = z > 0.1
    tested, agreeing = agreeing_matches(query, reference, points[ahead], true_points[ahead], tolerance_px=1.0)
    assert tested == ahead.sum() > 500
    return agreeing / tested


def test_warping_colour_pixels_between_frames_lands_on_the_scene(kinect):
    root, colour = kinect
    assert _checked_share(load_dataset(root), colour) > 0.97
    # read as before (the depth camera's K for colour, depth unregistered), the same warp misses
    assert _checked_share(load_dataset(root, intrinsics=(585, 585, 320, 240)), colour) < 0.2
    # given intrinsics are the colour camera's and turn the registration off: the right K alone is not enough
    assert _checked_share(load_dataset(root, intrinsics=(525, 525, 320, 240)), colour) < 0.2


def test_dataset_info_states_the_camera_and_registration(kinect):
    root, _ = kinect
    r = CliRunner().invoke(main, ["dataset", "info", str(root), "--json"])
    assert r.exit_code == 0, r.output
    assert json.loads(r.output)["camera"] == ("7-Scenes' Kinect (no camera-intrinsics.txt): colour fx = fy = 525, "
                                              "cx = 320, cy = 240; each depth map (fx = fy = 585) registered to it on load")
    r = CliRunner().invoke(main, ["--intrinsics", "520,521,319.5,239.5", "dataset", "info", str(root)])
    text = " ".join(r.output.replace("│", " ").split())  # the table's row, wrapped or not
    assert r.exit_code == 0 and ("camera intrinsics given (fx 520, fy 521, cx 319.5, cy 239.5); depth maps read as "
                                 "registered to colour") in text, r.output
