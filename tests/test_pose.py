"""Pose estimation from correspondence maps with exact ground truth (synthetic scenes): NRE and
LO-RANSAC recover the pose, GNC converges from a perturbed start, and wrong maps do not give a
confident wrong pose."""

import json
import re
from dataclasses import replace

import numpy as np
import pytest

from neurhal_loc.covisibility import grid_keypoints
from neurhal_loc.data import load_dataset
from neurhal_loc.errors import DatasetError
from neurhal_loc.geometry import make_pose, pose_errors, qvec_to_rotmat, relative_pose, warp
from neurhal_loc.localization import LocalizeOptions, localize
from neurhal_loc.geometry import pixel_to_network
from neurhal_loc.model.plane import MapPlane
from neurhal_loc.pose.nre import NREEstimator, build_correspondences
from neurhal_loc.pose.ransac import estimate_pose
from neurhal_loc.stores.maps import MapsReader, MapsWriter
from neurhal_loc.naming import records_path, settings_path
from neurhal_loc.stores.results import read_results

NETWORK = (320, 240)  # maps as if the network saw the 160x120 images at 320x240: 4 px per cell


def oracle_nll(cells_gt, plane, rng, outliers=0.2, noise=0.3, sigma=0.8, wrong=False):
    """Maps peaked at the true cells (with noise), a share of outliers peaked elsewhere."""
    W, H = plane.size
    gy, gx = np.mgrid[0:H, 0:W]
    centres = cells_gt + rng.normal(0, noise, cells_gt.shape)
    bad = rng.random(len(centres)) < outliers
    inside = np.isfinite(centres).all(1) & (centres[:, 0] >= 0) & (centres[:, 0] <= W - 1) & (centres[:, 1] >= 0) & (centres[:, 1] <= H - 1)
    if wrong:
        bad[:] = True
    centres[bad | ~inside] = rng.uniform([0, 0], [W - 1, H - 1], ((bad | ~inside).sum(), 2))
    logits = -((gx[None] - centres[:, 0, None, None]) ** 2 + (gy[None] - centres[:, 1, None, None]) ** 2) / (2 * sigma**2)
    logits -= logits.max((1, 2), keepdims=True)
    return (np.log(np.exp(logits).sum((1, 2), keepdims=True)) - logits).astype(np.float32)


def write_oracle_store(ds, pairs, path, wrong=False, seed=0, cell=4, network=NETWORK):
    """A maps.h5 of oracle maps for ``pairs``, keypoints on a ``cell`` px grid, as if seen at ``network`` size."""
    plane = MapPlane.for_image(network, 8, 0.5)
    settings = {"weights_id": "oracle", "model_config": {}, "gamma": 0.5, "network_size": list(network),
                "plane_size": list(plane.size), "log_omega": float(np.log(plane.cells + 1)), "max_cells": 128, "grid_cell": 8}
    rng = np.random.default_rng(seed)
    with MapsWriter(path, settings) as store:
        for q, r in pairs:
            ref, query = ds[r], ds[q]
            depth = ref.load_depth()
            kps = grid_keypoints(depth, cell)
            d = depth[kps[:, 1].astype(int), kps[:, 0].astype(int)]
            K_C = plane.K_C @ pixel_to_network(query.image_size, network)
            uv, z = warp(kps, d, ref.K, query.K, relative_pose(query.cam_from_world, ref.cam_from_world))
            cells = uv @ K_C[:2, :2].T + K_C[:2, 2]
            cells[z <= 0] = np.nan
            store.write(q, r, kps, d, K_C, oracle_nll(cells, plane, rng, wrong=wrong))
    return path


@pytest.fixture(scope="module")
def scene(small_scene_dir):
    return load_dataset(small_scene_dir)


@pytest.fixture(scope="module")
def PAIRS(scene):
    """Three pairs of distinct queries with overlap 0.15-0.6 (low to medium)."""
    from neurhal_loc.pairs import overlap_bin_pairs

    pairs, overlaps = overlap_bin_pairs(scene.frames, scene.frames, total=3, bins=(0.15, 0.3, 0.45, 0.6), seed=0)
    assert len(pairs) == 3
    return pairs


@pytest.mark.parametrize("estimator, max_deg, max_m", [("nre", 1.5, 0.05), ("lo-ransac", 2.5, 0.10)])
def test_oracle_maps_give_the_pose_back(scene, PAIRS, tmp_path, estimator, max_deg, max_m):
    store = write_oracle_store(scene, PAIRS, tmp_path / "maps.h5")
    out = tmp_path / "results.txt"
    summary = localize(scene, scene, PAIRS, out, LocalizeOptions(estimator, p3p_iterations=1500, maps=store))
    assert summary.localized == len(PAIRS), summary.failed
    poses = read_results(out)
    for q, _ in PAIRS:
        rot, trans = pose_errors(poses[q], scene[q].cam_from_world)
        assert rot < max_deg and trans < max_m, (q, rot, trans)
    records = [json.loads(l) for l in records_path(out).read_text().splitlines()]
    assert [r["status"] for r in records] == ["ok"] * len(PAIRS)


def test_identity_baseline_and_resume(scene, PAIRS, tmp_path):
    out = tmp_path / "results.txt"
    localize(scene, scene, PAIRS[:2], out, LocalizeOptions("identity"))
    summary = localize(scene, scene, PAIRS, out, LocalizeOptions("identity"))
    assert summary.skipped == 2 and summary.localized == 1
    poses = read_results(out)
    np.testing.assert_allclose(poses[PAIRS[2][0]], scene[PAIRS[2][1]].cam_from_world, atol=1e-8)
    assert len(records_path(out).read_text().splitlines()) == 3


def oracle_correspondences(scene, pair, tmp_path, seed):
    """The NRE estimator's input for one pair of oracle maps, and the query's true pose."""
    q, r = pair
    store = write_oracle_store(scene, [(q, r)], tmp_path / "maps.h5", seed=seed)
    with MapsReader(store) as reader:
        corr = build_correspondences([reader.read(q, r)], [scene[r]], scene[q].K)
    return corr, scene[q].cam_from_world


def test_gnc_converges_from_a_perturbed_pose(scene, PAIRS, tmp_path):
    corr, truth = oracle_correspondences(scene, PAIRS[1], tmp_path, seed=1)
    nudge = make_pose(qvec_to_rotmat([1.0, 0.02, -0.015, 0.01]), [0.08, -0.05, 0.06])
    start = nudge @ truth
    rot0, trans0 = pose_errors(start, truth)
    refined = NREEstimator().refine(corr, start)
    rot, trans = pose_errors(refined, truth)
    assert rot0 > 2.5 and trans0 > 0.08
    assert rot < rot0 / 3 and trans < trans0 / 3, (rot, trans)


@pytest.mark.parametrize("seed", [1, 2])
def test_the_refinement_over_cell_windows_lands_where_the_refinement_over_every_cell_does(scene, PAIRS, tmp_path,
                                                                                          monkeypatch, seed):
    """The refinement reads only the cells near each projection (CellWindow); with a window that holds every
    cell it is the plain refinement: the two poses agree (1e-4 degrees, the angle's own rounding; 1e-6 m), from a
    start far enough off that windows are drawn again as the pose moves."""
    from neurhal_loc.pose import nre

    corr, truth = oracle_correspondences(scene, PAIRS[seed], tmp_path, seed=seed)
    start = make_pose(qvec_to_rotmat([1.0, 0.03, -0.02, 0.015]), [0.12, -0.08, 0.1]) @ truth
    windowed = NREEstimator().refine(corr, start)
    monkeypatch.setattr(nre, "WINDOW_SIGMAS", 1e9)
    everything = NREEstimator().refine(corr, start)
    rot, trans = pose_errors(windowed, everything)
    assert rot < 1e-4 and trans < 1e-6, (rot, trans)
    assert pose_errors(windowed, truth)[0] < pose_errors(start, truth)[0] / 3


def test_an_extra_start_is_refined_and_wins_when_p3p_has_nothing(scene, PAIRS, tmp_path):
    corr, truth = oracle_correspondences(scene, PAIRS[1], tmp_path, seed=3)
    start = make_pose(qvec_to_rotmat([1.0, 0.02, -0.015, 0.01]), [0.08, -0.05, 0.06]) @ truth
    result = NREEstimator(iterations=0).estimate(corr, extra_starts=[start])  # no P3P sample at all
    rot, trans = pose_errors(result.cam_from_world, truth)
    assert result.start == "extra" and rot < 1.0 and trans < 0.03, (rot, trans)
    assert NREEstimator(iterations=0).estimate(corr).status == "p3p found no pose"


@pytest.mark.parametrize("estimator", ["nre", "lo-ransac"])
def test_wrong_maps_do_not_give_a_confident_wrong_pose(scene, PAIRS, tmp_path, estimator):
    store = write_oracle_store(scene, PAIRS, tmp_path / "maps.h5", wrong=True, seed=2)
    out = tmp_path / "results.txt"
    localize(scene, scene, PAIRS, out, LocalizeOptions(estimator, p3p_iterations=1000, maps=store))
    records = {json.loads(l)["query"]: json.loads(l) for l in records_path(out).read_text().splitlines()}
    poses = read_results(out)
    for q, _ in PAIRS:
        if records[q]["status"] == "ok":  # if a pose is given at all, it is not a confident wrong one
            rot, trans = pose_errors(poses[q], scene[q].cam_from_world)
            assert rot < 5 and trans < 0.2, records[q]
        elif estimator == "nre":
            assert "low support" in records[q]["reason"]
            assert len(records[q]["rejected_pose"]) == 7  # kept in the record: a looser threshold needs no rerun
        else:  # LO-RANSAC on the argmax: too few inliers, or too small a share of them
            assert "inlier" in records[q]["reason"], records[q]


def test_ransac_fails_below_three_points_and_on_noise():
    K = np.array([[100.0, 0, 50], [0, 100, 40], [0, 0, 1]])
    res = estimate_pose(np.zeros((2, 2)), np.ones((2, 3)), K, (100, 80))
    assert res.cam_from_world is None and "fewer than 3" in res.status
    rng = np.random.default_rng(0)
    res = estimate_pose(rng.uniform(0, 100, (60, 2)), rng.uniform(-1, 1, (60, 3)) + [0, 0, 4], K, (100, 80), max_error_px=2)
    assert res.cam_from_world is None and "inliers" in res.status


def test_hallucination_metrics_of_oracle_maps(scene, PAIRS, tmp_path):
    from neurhal_loc.evaluation import hallucination_metrics

    store = write_oracle_store(scene, PAIRS, tmp_path / "maps.h5", seed=4)
    res = hallucination_metrics(scene, PAIRS, store)
    assert res["pairs"] == 3
    identified = res["tasks"]["identified"]
    assert identified["nre_mean"] < 0.5 * identified["uniform_nre"]
    assert identified["argmax_px_median"] < 4.0 < identified["random_px_mean"]  # cells are 4 px here
    # oracle maps are all peaked (v near 1 everywhere): outpainting them by the pairs' motion keeps every
    # identified keypoint's best cell but a few (within one cell 0.7791 against 0.7787 here) and its NRE (3.12 against 3.14)
    outpainted = res["outpainted_maps"]["tasks"]["identified"]
    assert outpainted["keypoints"] == identified["keypoints"]
    assert outpainted["within_cell_share"] == pytest.approx(identified["within_cell_share"], abs=0.005)
    assert outpainted["nre_mean"] <= identified["nre_mean"] + 0.01


def test_resuming_with_another_estimator_is_refused(scene, PAIRS, tmp_path):
    from neurhal_loc.errors import DatasetError

    out = tmp_path / "results.txt"
    localize(scene, scene, PAIRS[:1], out, LocalizeOptions("identity"))
    store = write_oracle_store(scene, PAIRS[:1], tmp_path / "maps.h5")
    with pytest.raises(DatasetError, match="made with estimator = .identity., this run has .nre."):
        localize(scene, scene, PAIRS, out, LocalizeOptions("nre", maps=store))


def maps_with_localize_defaults(scene_dir, weights, tmp_path, defaults: dict, queries: int):
    """maps.h5 of ``queries`` queries against one reference, matched with ``weights`` carrying ``defaults``
    as their calibrated localize thresholds: (dataset, pairs, maps path)."""
    import torch

    from neurhal_loc.matching import MatchOptions, match_pairs
    from neurhal_loc.pairs import exhaustive_pairs

    ckpt = torch.load(weights, weights_only=False)
    ckpt["localize_defaults"] = defaults
    calibrated = tmp_path / "calibrated.pt"
    torch.save(ckpt, calibrated)
    ds = load_dataset(scene_dir)
    pairs = exhaustive_pairs(ds.names[:queries], ds.names[3:4])
    maps = tmp_path / "maps.h5"
    match_pairs(ds, ds, pairs, maps, MatchOptions(weights=calibrated, network_size=(96, 72)))
    return ds, pairs, maps


def test_thresholds_calibrated_in_the_checkpoint_reach_localize(small_scene_dir, tiny_weights, tmp_path):
    """A checkpoint's localize_defaults travel through maps.h5 and are localize's defaults; a value the
    user gives still wins."""
    from neurhal_loc.stores.maps import MapsReader

    defaults = {"min_support_fraction": 1.0, "argmax_min_inlier_ratio": 1.0}  # nothing here passes
    ds, pairs, maps = maps_with_localize_defaults(small_scene_dir, tiny_weights, tmp_path, defaults, queries=3)
    with MapsReader(maps) as reader:
        assert reader.attrs["localize_defaults"] == defaults

    def reasons(name, options):
        out = tmp_path / f"{name}.txt"
        localize(ds, ds, pairs, out, replace(options, maps=maps))
        return [json.loads(line).get("reason", "") for line in records_path(out).read_text().splitlines()]

    calibrated = reasons("nre", LocalizeOptions("nre", 200, min_support=0))
    assert calibrated and all(r.startswith("low support") for r in calibrated), calibrated
    reasons("argmax", LocalizeOptions("lo-ransac"))  # its tiny maps' argmax are all inliers: the setting says it
    assert json.loads(settings_path(tmp_path / "argmax.txt").read_text())["ransac_min_inlier_ratio"] == 1.0
    assert not any(r.startswith("low support") for r in reasons("given", LocalizeOptions("nre", 200, min_support=0, min_support_fraction=0.0)))


@pytest.mark.parametrize("defaults, shown", [({"min_confident_share": 5.0}, "min_confident_share is 5.0; it must be a number from 0 to 1"),
                                             ({"min_confident_support": "7"}, "min_confident_support is '7'; it must be an integer"),
                                             ({"hallucination_weight": float("nan")}, "hallucination_weight is nan"),
                                             ([0.5], "must be a table of thresholds")])
def test_thresholds_in_a_checkpoint_out_of_their_range_are_refused_naming_it(small_scene_dir, tiny_weights, tmp_path,
                                                                            defaults, shown):
    """A checkpoint's calibrated thresholds obey its options' rules: match refuses the file (one line naming it),
    and localize refuses maps.h5 carrying such values (written before the check)."""
    import h5py
    import torch

    from neurhal_loc.model.weights import load_model

    ckpt = torch.load(tiny_weights, weights_only=False)
    ckpt["localize_defaults"] = defaults
    bad = tmp_path / "bad.pt"
    torch.save(ckpt, bad)
    with pytest.raises(DatasetError, match=re.escape(f"{bad}: localize_defaults ") + ".*" + re.escape(shown.split("; ")[-1])):
        load_model(bad)
    ds, pairs, maps = maps_with_localize_defaults(small_scene_dir, tiny_weights, tmp_path, {}, queries=1)
    with h5py.File(maps, "r+") as f:  # as a store written before the check
        f.attrs["localize_defaults"] = json.dumps(defaults)
    with pytest.raises(DatasetError, match=re.escape(str(maps))):
        localize(ds, ds, pairs, tmp_path / "r.txt", LocalizeOptions("nre", 200, maps=maps))


def test_confident_support_counts_the_peaked_maps_a_pose_lands_on(scene, PAIRS, tmp_path):
    """A keypoint is confident at a pose when its map peaks at probability e^-1 or more and the pose lands
    on that peak: sharp maps at the truth count at the truth and hardly at a pose 5 deg off; flat maps never."""
    from neurhal_loc.pose.nre import correspondences_from_dense, project_cells

    corr, truth = oracle_correspondences(scene, PAIRS[1], tmp_path, seed=4)
    cells, z = project_cells(truth[:3, :3], truth[:3, 3], corr.points3d, corr.Kp)
    W, H = corr.plane_size
    inside = (z > 0) & (cells[:, 0] >= 1) & (cells[:, 0] <= W - 2) & (cells[:, 1] >= 1) & (cells[:, 1] <= H - 2)
    plane = MapPlane.for_image(NETWORK, 8, 0.5)
    sharp = oracle_nll(np.where(inside[:, None], cells, np.nan), plane, np.random.default_rng(0), outliers=0.0, noise=0.0, sigma=0.4)
    flat = np.full_like(sharp, corr.log_omega - 0.01)
    half = np.arange(len(sharp)) % 2 == 0
    nll = np.where(half[:, None, None], sharp, flat)
    dense = correspondences_from_dense(corr.points3d, corr.Kp, nll, corr.log_omega)
    estimator = NREEstimator()
    assert inside.sum() > 50
    at_truth = estimator.evaluate(dense, truth)
    # the flat half never counts; of the sharp half, those whose truth lies near a cell's corner peak below e^-1
    assert 0.85 * (inside & half).sum() <= at_truth.confident_support <= (inside & half).sum()
    off = make_pose(qvec_to_rotmat([1.0, 0.0, 0.044, 0.0]), [0.0, 0.0, 0.0]) @ truth  # 5 deg about y
    assert estimator.evaluate(dense, off).confident_support < 0.1 * at_truth.confident_support
    assert estimator.evaluate(correspondences_from_dense(corr.points3d, corr.Kp, flat, corr.log_omega), truth).confident_support == 0


def test_confident_keypoint_threshold_from_the_checkpoint_reaches_localize(small_scene_dir, tiny_weights, tmp_path):
    """A checkpoint's min_confident_support fails NRE poses with fewer confident keypoints, with the reason
    and the rejected pose in the record; --min-confident-support 0 keeps them."""
    defaults = {"min_support_fraction": 0.0, "min_confident_support": 100_000}
    ds, pairs, maps = maps_with_localize_defaults(small_scene_dir, tiny_weights, tmp_path, defaults, queries=2)

    def records(name, options):
        out = tmp_path / f"{name}.txt"
        localize(ds, ds, pairs, out, replace(options, maps=maps))
        return [json.loads(line) for line in records_path(out).read_text().splitlines()]

    strict_records = records("calibrated", LocalizeOptions("nre", 200, min_support=0))
    assert strict_records and all(r["reason"].startswith("few confident keypoints") and "< 100000" in r["reason"]
                                  and len(r["rejected_pose"]) == 7 for r in strict_records), strict_records
    kept = records("kept", LocalizeOptions("nre", 200, min_support=0, min_confident_support=0))
    assert all(r["status"] == "ok" and r["confident_support"] >= 0 for r in kept), kept


def test_hallucination_weight_keeps_broad_maps_of_a_wrong_motion_from_outvoting_sharp_ones(scene, PAIRS, tmp_path):
    """One keypoint in eight has a sharp map at its true cell; the rest (as the hidden keypoints of a low-overlap
    pair) broad maps, each mildly wrong the same way (their pair's hallucination errs as one). At full weight the
    broad maps carry NRE's pose toward their motion; with hallucination_weight 0.1 the sharp maps decide."""
    from neurhal_loc.pose.nre import correspondences_from_dense, project_cells

    corr, truth = oracle_correspondences(scene, PAIRS[1], tmp_path, seed=5)
    wrong = make_pose(qvec_to_rotmat([1.0, 0.0, 0.06, 0.0]), [0.25, 0.0, 0.0]) @ truth  # ~7 deg and 0.25 m off
    plane = MapPlane.for_image(NETWORK, 8, 0.5)
    sharp_at, z = project_cells(truth[:3, :3], truth[:3, 3], corr.points3d, corr.Kp)
    broad_at, _ = project_cells(wrong[:3, :3], wrong[:3, 3], corr.points3d, corr.Kp)
    rng = np.random.default_rng(0)
    sharp = oracle_nll(np.where((z > 0)[:, None], sharp_at, np.nan), plane, rng, outliers=0.0, noise=0.0, sigma=0.4)
    broad = oracle_nll(broad_at, plane, rng, outliers=0.0, noise=0.0, sigma=5.0)
    is_sharp = np.arange(len(sharp)) % 8 == 0
    dense = correspondences_from_dense(corr.points3d, corr.Kp, np.where(is_sharp[:, None, None], sharp, broad),
                                       corr.log_omega)
    assert dense.peaked.sum() <= is_sharp.sum() and dense.peaked.sum() > 0.8 * is_sharp.sum()
    full = NREEstimator(iterations=1000).estimate(dense)
    weighted = NREEstimator(iterations=1000, hallucination_weight=0.1).estimate(dense)
    full_rot, full_trans = pose_errors(full.cam_from_world, truth)
    rot, trans = pose_errors(weighted.cam_from_world, truth)
    assert rot < 1.0 and trans < 0.05, (rot, trans)
    assert full_rot > 2 * rot + 1.0 or full_trans > 2 * trans + 0.05, (full_rot, full_trans, rot, trans)
