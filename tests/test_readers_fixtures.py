"""The ScanNet, TUM RGB-D and manifest readers on small fixtures written as those datasets write files."""

import numpy as np
import pytest

from neurhal_loc.data import detect_layout, load_dataset, load_queries
from neurhal_loc.geometry import scale_intrinsics

from .layout_writers import write_manifest_json, write_manifest_text, write_scannet, write_tum


@pytest.fixture(scope="module")
def reference(small_scene_dir):
    return load_dataset(small_scene_dir)


def assert_same_frames(ds, reference, K_scale=None):
    assert len(ds) == len(reference)
    for f, r in zip(ds.frames, reference.frames):
        np.testing.assert_allclose(f.cam_from_world, r.cam_from_world, atol=1e-6)
        depth = f.load_depth(r.image_size)
        np.testing.assert_allclose(depth, r.load_depth(), atol=2e-4, equal_nan=True)


def test_scannet_reader_scales_intrinsics_and_skips_inf_poses(reference, small_scene_dir, tmp_path):
    root = write_scannet(small_scene_dir, tmp_path / "scene0000_00", color_scale=2, bad_pose_index=5)
    assert detect_layout(root) == "scannet"
    ds = load_dataset(root)
    assert len(ds) == len(reference) - 1
    assert len(ds.problems) == 1 and "inf" in ds.problems[0].problem and ds.problems[0].path.name == "5.txt"
    f0 = ds.frames[0]
    assert f0.name == "color/0.jpg" and f0.image_size == (320, 240)
    # K of the colour image; the depth map (160x120) is read with K scaled to its size
    np.testing.assert_allclose(f0.intrinsics((160, 120)), reference.frames[0].K, atol=1e-9)
    np.testing.assert_allclose(f0.K, scale_intrinsics(reference.frames[0].K, (160, 120), (320, 240)))
    assert f0.load_depth().shape == (240, 320)  # default: at the colour size
    kept = [r for i, r in enumerate(reference.frames) if i != 5]
    np.testing.assert_allclose(ds.frames[5].cam_from_world, kept[5].cam_from_world, atol=1e-6)
    np.testing.assert_allclose(ds.frames[3].load_depth((160, 120)), kept[3].load_depth(), equal_nan=True)


def test_tum_reader_associates_timestamps_and_divides_by_5000(reference, small_scene_dir, tmp_path):
    root = write_tum(small_scene_dir, tmp_path / "rgbd_dataset_freiburg1_fixture")
    assert detect_layout(root) == "tum"
    default = load_dataset(root)
    np.testing.assert_allclose(default.frames[0].K, [[525, 0, 319.5], [0, 525, 239.5], [0, 0, 1]])
    K = reference.frames[0].K
    ds = load_dataset(root, intrinsics=(K[0, 0], K[1, 1], K[0, 2], K[1, 2]))
    assert not ds.problems
    assert ds.frames[2].name == "rgb/1000.200000.png"
    assert ds.frames[0].depth_scale == pytest.approx(1 / 5000)
    assert_same_frames(ds, reference)


def test_manifest_json_and_text(reference, small_scene_dir, tmp_path):
    js = load_dataset(write_manifest_json(small_scene_dir, tmp_path / "json"))
    assert js.layout == "manifest"
    assert_same_frames(js, reference)
    np.testing.assert_allclose(js.frames[0].K, reference.frames[0].K)
    txt = load_dataset(write_manifest_text(small_scene_dir, tmp_path / "txt"))
    assert_same_frames(txt, reference)
    no_pose = load_dataset(write_manifest_text(small_scene_dir, tmp_path / "nopose", with_pose=False))
    assert not any(f.has_pose for f in no_pose) and all(f.has_depth for f in no_pose)


def test_query_list_in_colmap_convention(small_scene_dir, tmp_path):
    ref = load_dataset(small_scene_dir)
    f = ref.frames[0]
    w, h = f.image_size
    fx, cx, cy = f.K[0, 0], f.K[0, 2], f.K[1, 2]
    lst = tmp_path / "queries_with_intrinsics.txt"
    lst.write_text(
        f"frame-000000.color.png SIMPLE_PINHOLE {w} {h} {fx} {cx + 0.5} {cy + 0.5}\n"
        f"frame-000001.color.png PINHOLE {w} {h} {fx} {fx} {cx + 0.5} {cy + 0.5}\n"
        f"frame-000002.color.png SIMPLE_RADIAL {w} {h} {fx} {cx + 0.5} {cy + 0.5} 0.0\n"
    )
    queries = load_queries(small_scene_dir, lst)
    assert len(queries) == 3 and not any(q.has_depth or q.has_pose for q in queries)
    for q in queries:
        np.testing.assert_allclose(q.K, f.K, atol=1e-9)
    assert queries.frames[1].load_color().shape == (h, w, 3)
