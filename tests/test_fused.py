"""NRE over NeurHal's maps and local-feature matches together, ``--estimator auto`` and the reference-pose
fallback, on synthetic scenes with exact ground truth: the fused estimator recovers the pose where
either source alone fails, matches without reference depth are handled, and a match's map is the
closed form it claims to be."""

import json
from dataclasses import replace
import shutil

import cv2
import numpy as np
import pytest

from neurhal_loc.data import load_dataset
from neurhal_loc.evaluation import run_evaluation
from neurhal_loc.geometry import pose_errors, relative_pose, warp
from neurhal_loc.localization import LocalizeOptions, localize
from neurhal_loc.pose.match_terms import MatchTerms, match_nll, reward_moments, support_radius
from neurhal_loc.stores.matches import FeatureMatchWriter
from neurhal_loc.naming import records_path
from neurhal_loc.stores.results import read_results

from .test_pose import write_oracle_store


@pytest.fixture(scope="module")
def scene(small_scene_dir):
    return load_dataset(small_scene_dir)


@pytest.fixture(scope="module")
def pair(scene):
    """One pair of overlap 0.3-0.5."""
    from neurhal_loc.pairs import overlap_bin_pairs

    pairs, _ = overlap_bin_pairs(scene.frames, scene.frames, total=1, bins=(0.3, 0.5), seed=1)
    return pairs[0]


def true_matches(ds, q, r, count, rng):
    """(query pixels, reference pixels) of ``count`` reference pixels with depth that land in the query."""
    query, ref = ds[q], ds[r]
    depth = ref.load_depth()
    h, w = depth.shape
    cand = np.stack([rng.uniform(0, w - 1, 20 * count), rng.uniform(0, h - 1, 20 * count)], 1)
    d = depth[np.round(cand[:, 1]).astype(int), np.round(cand[:, 0]).astype(int)]
    ok = np.isfinite(d) & (d > 0)
    uv, z = warp(cand[ok], d[ok], ref.K, query.K, relative_pose(query.cam_from_world, ref.cam_from_world))
    W, H = query.image_size
    inside = (z > 0) & (uv[:, 0] >= 0) & (uv[:, 0] <= W - 1) & (uv[:, 1] >= 0) & (uv[:, 1] <= H - 1)
    assert inside.sum() >= count
    return uv[inside][:count], cand[ok][inside][:count]


def write_matches(path, ds, q, r, kq, kr):
    """A matches.h5 (and its features.h5) where query keypoint i matches reference keypoint i."""
    return write_pair_matches(path, ds, {(q, r): (kq, kr)})


def write_pair_matches(path, ds, matches: dict):
    """``matches``: (query, reference) -> (query pixels, reference pixels), i-th to i-th; one image is in one pair only."""
    writer = FeatureMatchWriter(path.with_name(path.stem + "-features.h5"), path)
    for (q, r), (kq, kr) in matches.items():
        writer.write_features(q, kq.astype(np.float32), np.ones(len(kq)), np.zeros((len(kq), 4)), ds[q].image_size)
        writer.write_features(r, kr.astype(np.float32), np.ones(len(kr)), np.zeros((len(kr), 4)), ds[r].image_size)
        writer.write_matches(q, r, np.arange(len(kq), dtype=np.int32), np.ones(len(kq), np.float32))
    writer.close()
    return path


def corrupted(kq, ds, q, share, rng):
    """``kq`` with ``share`` of its points moved anywhere in the query image."""
    out = kq.copy()
    bad = rng.random(len(out)) < share
    W, H = ds[q].image_size
    out[bad] = rng.uniform([0, 0], [W - 1, H - 1], (bad.sum(), 2))
    return out


def localize_one_scene(ds, pairs, out, maps, options):
    localize(ds, ds, pairs, out, replace(options, maps=maps))
    records = {json.loads(line)["query"]: json.loads(line) for line in records_path(out).read_text().splitlines()}
    return read_results(out), records


def right(pose, truth, deg=2.0, metres=0.1):
    if pose is None:
        return False
    rot, trans = pose_errors(pose, truth)
    return rot < deg and trans < metres


def test_oracle_maps_rescue_corrupted_matches(scene, pair, tmp_path):
    q, r = pair
    rng = np.random.default_rng(0)
    kq, kr = true_matches(scene, q, r, 60, rng)
    matches = write_matches(tmp_path / "m.h5", scene, q, r, corrupted(kq + rng.normal(0, 0.5, kq.shape), scene, q, 0.9, rng), kr)
    maps = write_oracle_store(scene, [pair], tmp_path / "maps.h5")
    alone, _ = localize_one_scene(scene, [pair], tmp_path / "matches.txt", None, LocalizeOptions("lo-ransac", matches=matches))
    fused, records = localize_one_scene(scene, [pair], tmp_path / "fused.txt", maps,
                              LocalizeOptions("nre", p3p_iterations=1500, matches=matches))
    truth = scene[q].cam_from_world
    assert not right(alone.get(q), truth), "90% outliers should defeat LO-RANSAC on 60 matches"
    assert right(fused.get(q), truth), records[q]
    assert records[q]["matches"] == 60 and records[q]["support"] > 0


def test_matches_rescue_wrong_maps(scene, pair, tmp_path):
    q, r = pair
    rng = np.random.default_rng(1)
    kq, kr = true_matches(scene, q, r, 60, rng)
    matches = write_matches(tmp_path / "m.h5", scene, q, r, corrupted(kq + rng.normal(0, 0.5, kq.shape), scene, q, 0.3, rng), kr)
    maps = write_oracle_store(scene, [pair], tmp_path / "maps.h5", wrong=True)
    alone, alone_records = localize_one_scene(scene, [pair], tmp_path / "maps.txt", maps, LocalizeOptions("nre", p3p_iterations=1500))
    truth = scene[q].cam_from_world
    assert not right(alone.get(q), truth), alone_records[q]
    for estimator, joint in (("nre", False), ("auto", False), ("auto", True)):
        fused, records = localize_one_scene(scene, [pair], tmp_path / f"{estimator}-{joint}.txt", maps,
                                  LocalizeOptions(estimator, p3p_iterations=1500, matches=matches, auto_joint_refinement=joint))
        assert right(fused.get(q), truth), records[q]
        assert records[q]["match_support"] >= 20
    assert records[q]["path"] == "matches" and "match inliers" in records[q]["path_reason"]
    assert records[q]["joint_refinement"] in ("kept", "dropped")
    keep_all = LocalizeOptions("nre", p3p_iterations=300, matches=matches, min_support=0, min_support_fraction=0.0)
    fused, records = localize_one_scene(scene, [pair], tmp_path / "keep-all.txt", maps, keep_all)  # no keypoint requirement
    assert records[q]["status"] == "ok" and q in fused


def test_auto_falls_back_to_fused_nre_when_matches_are_few(scene, pair, tmp_path):
    q, r = pair
    rng = np.random.default_rng(2)
    kq, kr = true_matches(scene, q, r, 8, rng)  # too few for LO-RANSAC's 12 inliers
    matches = write_matches(tmp_path / "m.h5", scene, q, r, kq, kr)
    maps = write_oracle_store(scene, [pair], tmp_path / "maps.h5")
    poses, records = localize_one_scene(scene, [pair], tmp_path / "auto.txt", maps,
                              LocalizeOptions("auto", p3p_iterations=1500, matches=matches))
    assert records[q]["path"] == "nre" and "below" in records[q]["path_reason"]
    assert right(poses.get(q), scene[q].cam_from_world), records[q]
    assert records[q]["matches"] == 8


def test_fused_support_counts_the_maps_confident_keypoints_when_asked(scene, pair, tmp_path):
    """NRE over maps and few matches: with a confident-keypoint count required, the maps' share of the
    support test is their weaker one, so maps without sharp peaks (the oracle's sigma 0.8 cells peaks at
    about 0.25) cannot carry 8 matches over the bar; without it they do."""
    q, r = pair
    rng = np.random.default_rng(2)
    kq, kr = true_matches(scene, q, r, 8, rng)
    matches = write_matches(tmp_path / "m.h5", scene, q, r, kq, kr)
    maps = write_oracle_store(scene, [pair], tmp_path / "maps.h5")
    base = LocalizeOptions("nre", p3p_iterations=1500, matches=matches, min_support_fraction=0.0)
    kept, kept_records = localize_one_scene(scene, [pair], tmp_path / "share.txt", maps, replace(base, min_confident_support=0))
    assert right(kept.get(q), scene[q].cam_from_world), kept_records[q]
    strict, records = localize_one_scene(scene, [pair], tmp_path / "confident.txt", maps, replace(base, min_confident_support=5))
    assert q not in strict and records[q]["confident_support"] == 0
    assert "0 confident of 5" in records[q]["reason"] and len(records[q]["rejected_pose"]) == 7
    assert records[q]["reason"].startswith("low support (maps 0.00 of their threshold")


def test_the_summary_groups_failures_that_differ_in_numbers_and_counts_autos_paths(tmp_path):
    """One line per kind of failure with an example, not one per number; auto's two paths counted."""
    from collections import Counter

    from neurhal_loc.localization import LocalizeSummary

    summary = LocalizeSummary(localized=5, failed={"a": "low support (9 < 12 keypoints)", "b": "low support (3 < 12 keypoints)",
                                                   "c": "no maps for the pair", "d": "low support (0 < 12 keypoints)",
                                                   "e": "only 6 inliers (< 12)", "f": "only 11 inliers (< 12)"},
                              paths=Counter(matches=4, nre=1))
    lines = summary.lines(tmp_path / "r.txt")
    assert lines[1] == "  auto: 4 took the matches' LO-RANSAC pose, 1 NRE over the maps and the matches"
    assert lines[2] == "  failed 3x: low support (e.g. 9 < 12 keypoints)"  # the kind said once
    assert lines[3] == "  failed 2x: only N inliers (N 6-11; e.g. only 6 inliers (< 12))"  # a number in the kind: its range
    assert lines[4] == "  failed 1x: no maps for the pair" and len(lines) == 5


def test_matches_without_reference_depth(scene, pair, tmp_path, small_scene_dir):
    """Matched reference keypoints where the depth is missing are dropped and counted; with no maps and no
    match left, the query fails with a reason, and the batch goes on."""
    q, r = pair
    root = tmp_path / "room"
    shutil.copytree(small_scene_dir, root)
    ds = load_dataset(root)
    depth_png = ds[r].depth_path
    depth = cv2.imread(str(depth_png), cv2.IMREAD_UNCHANGED)
    depth[:, : depth.shape[1] // 2] = 0  # the left half has no depth
    cv2.imwrite(str(depth_png), depth)
    ds = load_dataset(root)
    rng = np.random.default_rng(3)
    kq, kr = true_matches(ds, q, r, 30, rng)  # all on the right half
    kr_left = kr.copy()
    kr_left[:, 0] = rng.uniform(0, depth.shape[1] // 2 - 3, len(kr))
    both = write_matches(tmp_path / "both.h5", ds, q, r, np.r_[kq, kq], np.r_[kr, kr_left])
    poses, records = localize_one_scene(ds, [pair], tmp_path / "nre.txt", None, LocalizeOptions("nre", p3p_iterations=1500, matches=both))
    assert records[q]["matches_without_depth"] == 30 and records[q]["matches"] == 30
    assert right(poses.get(q), ds[q].cam_from_world), records[q]
    none = write_matches(tmp_path / "none.h5", ds, q, r, kq, kr_left)
    poses, records = localize_one_scene(ds, [pair], tmp_path / "none.txt", None, LocalizeOptions("nre", matches=none))
    assert q not in poses and records[q]["status"] == "failed"
    assert "no matches with reference depth" in records[q]["reason"]


def test_fallback_gives_the_reference_pose_marked_prior(scene, pair, tmp_path):
    q, r = pair
    maps = write_oracle_store(scene, [pair], tmp_path / "maps.h5", wrong=True)
    options = LocalizeOptions("nre", p3p_iterations=300, min_support_fraction=0.99, fallback="reference-pose")
    poses, records = localize_one_scene(scene, [pair], tmp_path / "results.txt", maps, options)
    np.testing.assert_allclose(poses[q], scene[r].cam_from_world, atol=1e-8)
    assert records[q]["status"] == "prior" and records[q]["prior_reference"] == r and "low support" in records[q]["reason"]
    metrics = run_evaluation(scene, [pair], tmp_path / "pairs.txt", {"NeurHal": tmp_path / "results.txt"}, tmp_path / "report")
    methods = metrics["methods"]
    assert set(methods) == {"NeurHal", "NeurHal +prior poses"}
    assert methods["NeurHal"]["localized"] == 0 and methods["NeurHal +prior poses"]["localized"] == 1


def test_a_match_map_is_its_closed_form():
    """NLL = -ln((1 - e) N(u; m, s^2) + e / |Omega|) in cells, truncated at ln|Omega|; a proper density over
    the plane; support within the closed-form radius; reward moments as a direct 2-D sum gives them."""
    W, H, stride_px = 80, 60, 8.0
    log_omega = float(np.log(W * H + 1))
    sigma_px, e = 2.8, 0.04
    sigma = sigma_px / stride_px  # pixels to cells, as localize converts with K_C's scale
    m = np.array([[40.3, 29.6]])
    terms = MatchTerms(np.zeros((1, 3)), np.ones((1, 4)), m, sigma, e)
    step = 0.02
    gx, gy = np.meshgrid(np.arange(-0.5, W - 0.5, step), np.arange(-0.5, H - 0.5, step))
    u = np.stack([gx, gy], -1).reshape(-1, 1, 2)
    nll = match_nll(u, np.ones(u.shape[:2]), terms, log_omega)[:, 0]
    d2 = ((u[:, 0] - m[0]) ** 2).sum(1)
    expected = -np.log((1 - e) * np.exp(-d2 / (2 * sigma**2)) / (2 * np.pi * sigma**2) + e / np.exp(log_omega))
    np.testing.assert_allclose(nll, np.minimum(expected, log_omega), rtol=1e-9)
    # untruncated, the mixture integrates to one over the plane (|Omega| cells of area one, the +1 aside)
    assert abs(np.exp(-expected).sum() * step**2 - (1 - e) - e * W * H / np.exp(log_omega)) < 1e-3
    assert np.isclose(nll.min(), -np.log((1 - e) / (2 * np.pi * sigma**2) + e / np.exp(log_omega)), atol=1e-3)
    assert match_nll(np.array([[[0.0, 0.0]]]), np.ones((1, 1)), terms, log_omega)[0, 0] == log_omega  # far: truncated
    assert match_nll(m[None], -np.ones((1, 1)), terms, log_omega)[0, 0] == log_omega  # behind the camera
    radius = support_radius(sigma, e, log_omega, 3.0)
    inside = np.sqrt(d2) < radius
    assert np.all(nll[inside] <= log_omega - 3.0 + 1e-9) and np.all(nll[~inside] >= log_omega - 3.0 - 1e-9)
    mass, variance = reward_moments(sigma, e, log_omega)
    reward = np.maximum(log_omega - expected, 0)
    assert np.isclose(mass, reward.sum() * step**2, rtol=1e-2)
    assert np.isclose(variance, (reward * (u[:, 0, 0] - m[0, 0]) ** 2).sum() * step**2 / mass, rtol=2e-2)
