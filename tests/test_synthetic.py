"""Synthetic scenes: deterministic, exact depth and poses, readable as a 7-Scenes dataset."""

import numpy as np

from neurhal_loc.data import load_dataset
from neurhal_loc.data.synthetic import SceneConfig, SyntheticScene
from neurhal_loc.geometry import invert_pose, lift_depth_map, transform_points

TINY = SceneConfig(frames=4, width=96, height=72)


def test_same_seed_same_scene_other_seed_other_scene():
    a = SyntheticScene.generate(11, TINY)
    b = SyntheticScene.generate(11, TINY)
    c = SyntheticScene.generate(12, TINY)
    np.testing.assert_array_equal(a.render_color(a.poses[1]), b.render_color(b.poses[1]))
    np.testing.assert_array_equal(a.render_depth(a.poses[1]), b.render_depth(b.poses[1]))
    assert not np.allclose(a.poses, c.poses)


def test_depth_is_exact_geometry(small_scene):
    """Lifted depth pixels lie on the room's walls or on a box face."""
    pose = small_scene.poses[4]
    depth = small_scene.render_depth(pose)
    assert np.isfinite(depth).all() and depth.min() > 0.05
    X = transform_points(invert_pose(pose), lift_depth_map(depth, small_scene.K).reshape(-1, 3))
    on_room = np.min(np.abs(np.concatenate([X, small_scene.room - X], 1)), axis=1) < 1e-6
    on_box = np.zeros(len(X), bool)
    for lo, hi in small_scene.boxes:
        inside = np.all((X > lo - 1e-6) & (X < hi + 1e-6), axis=1)
        on_face = np.min(np.abs(np.concatenate([X - lo, hi - X], 1)), axis=1) < 1e-6
        on_box |= inside & on_face
    assert (on_room | on_box).mean() > 0.999


def test_written_scene_reads_back_as_7scenes(small_scene, small_scene_dir):
    ds = load_dataset(small_scene_dir)
    assert ds.layout == "7scenes" and len(ds) == small_scene.poses.shape[0]
    f = ds.frames[7]
    assert f.image_size == (160, 120)
    np.testing.assert_allclose(f.cam_from_world, small_scene.poses[7], atol=1e-9)
    np.testing.assert_allclose(f.load_depth(), small_scene.render_depth(small_scene.poses[7]), atol=6e-4)  # mm PNG
    np.testing.assert_array_equal(f.load_color(), small_scene.render_color(small_scene.poses[7]))
    geometry = SyntheticScene.load_geometry(small_scene_dir)
    np.testing.assert_allclose(geometry.boxes, small_scene.boxes)
    np.testing.assert_allclose(geometry.poses, small_scene.poses)


def test_textures_from_real_images_are_used():
    rng = np.random.default_rng(0)
    photo = rng.integers(0, 255, (120, 160, 3), dtype=np.uint8)
    scene = SyntheticScene.generate(2, TINY, texture_images=[photo])
    plain = SyntheticScene.generate(2, TINY)
    assert not np.array_equal(scene.render_color(scene.poses[0]), plain.render_color(plain.poses[0]))
