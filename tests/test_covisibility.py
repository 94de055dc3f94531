"""Keypoint labels and visual overlap against the synthetic renderer's own ground truth."""

import numpy as np
import pytest

from neurhal_loc.covisibility import (
    Label,
    covisibility_ratios,
    grid_keypoints,
    label_counts,
    label_keypoints,
    load_for_covisibility,
    overlap_matrix,
)
from neurhal_loc.data import load_dataset
from neurhal_loc.data.synthetic import SceneConfig, SyntheticScene
from neurhal_loc.geometry import invert_pose, lift, relative_pose, transform_points


def test_grid_keypoints_drop_invalid_depth_and_discontinuities():
    depth = np.full((64, 64), 2.0, np.float32)
    depth[:, 40:] = 4.0  # a depth step between columns 39 and 40: the keypoints at x = 40 sit on it
    depth[8, 8] = np.nan
    kps = {tuple(p) for p in grid_keypoints(depth, cell=16)}
    expected = {(x, y) for x in (8.0, 24.0, 56.0) for y in (8.0, 24.0, 40.0, 56.0)} - {(8.0, 8.0)}
    assert kps == expected
    # a hole next to a keypoint does not count as a discontinuity
    depth[:, 39] = np.nan
    assert (40.0, 24.0) in {tuple(p) for p in grid_keypoints(depth, cell=16)}


def test_checkerboard_keypoints_are_every_other_grid_point_on_the_network_cells():
    depth = np.full((48, 64), 2.0, np.float32)
    depth[4, 20] = np.nan  # a checkerboard point with no depth: dropped as on the full grid
    full = {tuple(p) for p in grid_keypoints(depth, cell=8, first=4)}
    board = {tuple(p) for p in grid_keypoints(depth, cell=8, first=4, checkerboard=True)}
    assert board < full and len(board) == (8 * 6) // 2 - 1
    # every kept point is a grid point whose column + row index is even; its four grid neighbours are left out
    assert all(((x - 4) / 8 + (y - 4) / 8) % 2 == 0 for x, y in board)
    assert (4.0, 4.0) in board and (12.0, 4.0) not in board and (4.0, 12.0) not in board and (12.0, 12.0) in board


def test_labels_agree_with_the_renderer_ground_truth(small_scene, small_scene_dir):
    ds = load_dataset(small_scene_dir)
    agree = total = 0
    counts = {"identified": 0, "inpainted": 0, "outpainted": 0}
    for i in range(0, len(ds), 3):
        for j in range(1, len(ds), 4):
            if i == j:
                continue
            a, b = ds.frames[i], ds.frames[j]
            da, db = a.load_depth(), b.load_depth()
            kps = grid_keypoints(da, cell=8)
            labels = label_keypoints(kps, da, a.K, db, b.K, relative_pose(b.cam_from_world, a.cam_from_world))
            X_world = transform_points(invert_pose(a.cam_from_world), lift(kps, da[kps[:, 1].astype(int), kps[:, 0].astype(int)], a.K))
            truth = small_scene.visibility_labels(X_world, b.cam_from_world)
            agree += int((labels == truth).sum())
            total += len(kps)
            for k, v in label_counts(labels).items():
                counts[k] += v
    assert agree / total > 0.97, agree / total
    assert all(v > 0 for v in counts.values()), counts
    assert counts["inpainted"] > 0.02 * counts["identified"]


def test_overlap_decreases_as_the_camera_turns_away():
    scene = SyntheticScene.generate(seed=5, config=SceneConfig(frames=2, width=160, height=120))
    base = scene.poses[0]
    poses = []
    for deg in range(0, 75, 8):
        a = np.radians(deg)
        yaw = np.array([[np.cos(a), 0, np.sin(a), 0], [0, 1, 0, 0], [-np.sin(a), 0, np.cos(a), 0], [0, 0, 0, 1]])
        poses.append(yaw @ base)  # rotate about the camera's own vertical axis
    depths = [scene.render_depth(p) for p in poses]
    overlap = overlap_matrix(covisibility_ratios(depths, [scene.K] * len(poses), poses, cell=8))
    row = overlap[0]
    assert row[0] == pytest.approx(1.0)
    assert np.all(np.diff(row) <= 1e-6), row
    assert row[-1] < 0.3 * row[1]


def test_covisibility_matrix_matches_pairwise_labels(small_scene_dir):
    ds = load_dataset(small_scene_dir)
    frames = ds.frames[:8]
    depths, Ks, poses = load_for_covisibility(frames, (160, 120))
    ratios = covisibility_ratios(depths, Ks, poses, cell=8, chunk_points=500)  # several chunks
    for i, j in [(0, 1), (2, 5), (7, 3)]:
        kps = grid_keypoints(depths[i], cell=8)
        labels = label_keypoints(kps, depths[i], Ks[i], depths[j], Ks[j], relative_pose(poses[j], poses[i]))
        assert ratios[i, j] == pytest.approx((labels == Label.IDENTIFIED).mean(), abs=1e-6)
    overlap = overlap_matrix(ratios)
    np.testing.assert_allclose(overlap, overlap.T)
    assert np.allclose(np.diag(overlap), 1.0)


def test_synthetic_trajectory_covers_the_overlap_range(small_scene_dir):
    ds = load_dataset(small_scene_dir)
    overlap = overlap_matrix(covisibility_ratios(*load_for_covisibility(ds.frames, (160, 120)), cell=8))
    values = overlap[np.triu_indices(len(ds), 1)]
    for lo, hi in [(0.02, 0.2), (0.2, 0.4), (0.4, 0.8)]:
        assert ((values >= lo) & (values < hi)).sum() >= 5, (lo, hi)
