"""NRE divides the prior that a pair's hidden maps share out of them (pose/shared_prior.py): a mode every hidden
keypoint's map puts mass on no longer outvotes the true pose, and maps seen in the query are left as they are."""

from dataclasses import replace

import numpy as np
import pytest

from neurhal_loc.data import load_dataset
from neurhal_loc.geometry import make_pose, pose_errors
from neurhal_loc.localization import LocalizeOptions, localize
from neurhal_loc.model.plane import MapPlane
from neurhal_loc.pose.nre import NREEstimator, build_correspondences, project_cells
from neurhal_loc.pose.shared_prior import divide_shared_prior, off_image_cells
from neurhal_loc.stores.maps import MapsReader, MapsWriter
from neurhal_loc.stores.results import read_results

from .test_pose import NETWORK, write_oracle_store

SHARED_MODE = np.array([6.0, 5.0])  # an off-image cell of the plane (the image spans cells 20-59 x 15-44)


def gaussian_mass(centres: np.ndarray, plane: MapPlane, sigma: float) -> np.ndarray:
    """(N, H, W) normalised Gaussians at ``centres`` (N, 2) cells."""
    W, H = plane.size
    gy, gx = np.mgrid[0:H, 0:W]
    logits = -((gx[None] - centres[:, 0, None, None]) ** 2 + (gy[None] - centres[:, 1, None, None]) ** 2) / (2 * sigma**2)
    mass = np.exp(logits - logits.max((1, 2), keepdims=True))
    return mass / mass.sum((1, 2), keepdims=True)


@pytest.fixture(scope="module")
def scene(small_scene_dir):
    return load_dataset(small_scene_dir)


@pytest.fixture()
def hidden_maps_store(scene, tmp_path):
    """A pair whose every map is hidden (no peak above 0.37): a broad part at the keypoint's true cell and a larger
    part on one mode that all of them share, as a learned hallucination's maps of a low-overlap pair do."""
    from neurhal_loc.pairs import overlap_bin_pairs

    (q, r), = overlap_bin_pairs(scene.frames, scene.frames, total=1, bins=(0.45, 0.6), seed=0)[0]
    oracle = write_oracle_store(scene, [(q, r)], tmp_path / "oracle.h5")
    with MapsReader(oracle) as reader:
        pair = reader.read(q, r)
        settings = {k: reader.attrs[k] for k in ("weights_id", "gamma", "network_size", "plane_size", "log_omega",
                                                  "max_cells", "grid_cell")}
    truth = scene[q].cam_from_world
    corr = build_correspondences([pair], [scene[r]], scene[q].K)
    at, z = project_cells(truth[:3, :3], truth[:3, 3], corr.points3d, corr.Kp)
    plane = MapPlane.for_image(NETWORK, 8, 0.5)
    own = gaussian_mass(np.where((z > 0)[:, None], at, SHARED_MODE), plane, 1.5)
    shared = gaussian_mass(SHARED_MODE[None], plane, 1.2)
    nll = -np.log(0.3 * own + 0.7 * shared + 1e-12).astype(np.float32)
    path = tmp_path / "hidden.h5"
    with MapsWriter(path, settings) as store:
        store.write(q, r, pair.keypoints, pair.depth, pair.K_C, nll)
    return path, (q, r), truth


def test_a_mode_every_hidden_map_shares_no_longer_outvotes_the_true_pose(scene, hidden_maps_store, tmp_path):
    path, (q, r), truth = hidden_maps_store
    with MapsReader(path) as reader:
        pair = reader.read(q, r)
    divided_pair = divide_shared_prior(pair, scene[q].image_size)
    kept, divided = (build_correspondences([p], [scene[r]], scene[q].K) for p in (pair, divided_pair))
    assert not kept.peaked.any()
    # a pose far behind the true one, turned so that every keypoint lands on the shared mode: NRE's collapse
    centroid = kept.points3d.mean(0)
    fx, fy, cx, cy = kept.Kp[0]
    toward_mode = np.array([(SHARED_MODE[0] - cx) / fx, (SHARED_MODE[1] - cy) / fy, 1.0])
    R = truth[:3, :3]
    collapse = make_pose(R, 60.0 * toward_mode - R @ centroid)
    estimator = NREEstimator(iterations=500)
    assert estimator.evaluate(kept, collapse).cost < estimator.evaluate(kept, truth).cost
    assert estimator.evaluate(divided, truth).cost < estimator.evaluate(divided, collapse).cost

    poses = {}
    for divide in (True, False):
        out = tmp_path / f"divide_{divide}.txt"
        options = LocalizeOptions("nre", maps=path, p3p_iterations=1000, min_support_fraction=0.0,
                                  min_confident_support=0, min_confident_share=0.0, divide_shared_prior=divide)
        localize(scene, scene, [(q, r)], out, options)
        poses[divide] = read_results(out).get(q)
    rot, trans = pose_errors(poses[True], truth)
    assert rot < 2.0 and trans < 0.1, (rot, trans)
    if poses[False] is not None:  # without the division NRE lands elsewhere, or fails the support test
        assert pose_errors(poses[False], truth)[1] > 4 * trans + 0.1


def test_maps_seen_in_the_query_are_left_as_they_are(scene, hidden_maps_store):
    path, (q, r), _ = hidden_maps_store
    with MapsReader(path) as reader:
        pair = reader.read(q, r)
    # a third of the keypoints seen: a sharp map (peak NLL 0.1) at their first stored cell
    seen = np.arange(len(pair.keypoints)) % 3 == 0
    nll = [np.concatenate([[0.1], n[1:]]).astype(np.float32) if s else n for n, s in zip(pair.cells_nll, seen)]
    pair = replace(pair, cells_nll=nll)
    divided = divide_shared_prior(pair, scene[q].image_size)
    for k in np.flatnonzero(seen):
        np.testing.assert_array_equal(divided.cells_index[k], pair.cells_index[k])
        np.testing.assert_array_equal(divided.cells_nll[k], pair.cells_nll[k])
    # the hidden ones lose their mass on the shared mode and keep their own part; in the image nothing changes
    W = pair.plane_size[0]
    mode = int(SHARED_MODE[1]) * W + int(SHARED_MODE[0])
    hidden = np.flatnonzero(~seen)
    assert all(mode in pair.cells_index[k] for k in hidden)
    assert not any(mode in divided.cells_index[k] for k in hidden)
    assert all(len(divided.cells_index[k]) > 0 for k in hidden)
    off = off_image_cells(pair, scene[q].image_size)
    assert off.sum() == pair.plane_size[0] * pair.plane_size[1] * 3 // 4  # gamma 0.5: the image is a quarter
    for k in hidden:
        inside = ~off[pair.cells_index[k]]
        kept = dict(zip(divided.cells_index[k].tolist(), divided.cells_nll[k].tolist()))
        assert all(kept[c] == n for c, n in zip(pair.cells_index[k][inside].tolist(), pair.cells_nll[k][inside].tolist()))


def test_a_pair_with_one_hidden_map_has_no_shared_prior(scene, hidden_maps_store):
    path, (q, r), _ = hidden_maps_store
    with MapsReader(path) as reader:
        pair = reader.read(q, r)
    one = [n if k == 0 else np.concatenate([[0.1], n[1:]]).astype(np.float32) for k, n in enumerate(pair.cells_nll)]
    pair = replace(pair, cells_nll=one)
    assert divide_shared_prior(pair, scene[q].image_size) is pair
