"""NRE's argmax agreement (localize --argmax-agreement, on by default): a pose with its supporting keypoints that
fails NRE's confident share is given where LO-RANSAC on the same maps' argmax, passing its own inlier share, lands
close to it, and only there.
On a real low-overlap HoloLens pair, with the share test set so high that NRE's pose fails it."""

import json
import re

import numpy as np
import pytest

from neurhal_loc.data import load_dataset
from neurhal_loc.geometry import pose_errors
from neurhal_loc.localization import LocalizeOptions, localize
from neurhal_loc.matching import MatchOptions, match_pairs
from neurhal_loc.naming import records_path
from neurhal_loc.stores.results import pose_vector, read_results

SIZE = (384, 288)
PAIR = ("images/00215.png", "images/00193.png")  # query, reference: 8% overlap
UNREACHABLE_SHARE = 0.99  # no pose has 99% of its peaked keypoints agree: NRE's own test fails


@pytest.fixture(scope="module")
def pair_maps(hololens_dir, tmp_path_factory):
    ds = load_dataset(hololens_dir)
    out = tmp_path_factory.mktemp("agreement") / "maps.h5"
    match_pairs(ds, ds, [PAIR], out, MatchOptions(network_size=SIZE, precision="fp32", rotation_search=False))
    return ds, out


def localized(ds, maps, path, **options):
    localize(ds, ds, [PAIR], path, LocalizeOptions("nre", maps=maps, min_confident_share=UNREACHABLE_SHARE, **options))
    record = json.loads(records_path(path).read_text().splitlines()[0])
    return read_results(path).get(PAIR[0]), record


def test_a_pose_the_argmax_agrees_with_is_given_and_right(pair_maps, tmp_path):
    ds, maps = pair_maps
    pose, record = localized(ds, maps, tmp_path / "agree.txt")
    assert pose is not None, record
    assert record["accepted_by"].startswith("argmax agreement, after few peaked keypoints agree")
    assert record["argmax_agreement"]["m"] <= 0.5 and record["argmax_agreement"]["deg"] <= 10
    rotation_deg, translation_m = pose_errors(pose, ds[PAIR[0]].cam_from_world)
    assert rotation_deg < 20 and translation_m < 1.5, (rotation_deg, translation_m)


def test_without_agreement_the_same_pose_is_refused_and_kept_in_the_record(pair_maps, tmp_path):
    ds, maps = pair_maps
    pose, record = localized(ds, maps, tmp_path / "off.txt", argmax_agreement=False)
    assert pose is None and record["status"] == "failed" and "rejected_pose" in record
    assert record["reason"].startswith("few peaked keypoints agree") and "argmax_agreement" not in record
    given, _ = localized(ds, maps, tmp_path / "on.txt")
    # agreement gives NRE's own pose, not the argmax's
    assert np.allclose(pose_vector(given), record["rejected_pose"], atol=1e-6)


def test_an_argmax_pose_that_fails_its_own_inlier_share_accepts_nothing(pair_maps, tmp_path):
    ds, maps = pair_maps
    pose, record = localized(ds, maps, tmp_path / "weak.txt", ransac_min_inlier_ratio=0.99)
    assert pose is None and "LO-RANSAC on the argmax too weak to agree" in record["reason"]


def test_agreement_does_not_stand_in_for_too_few_supporting_keypoints(pair_maps, tmp_path):
    ds, maps = pair_maps
    pose, record = localized(ds, maps, tmp_path / "support.txt", min_support=100_000)
    assert pose is None and record["reason"].startswith("low support") and "argmax_agreement" not in record


def test_an_argmax_pose_farther_than_the_tolerance_accepts_nothing_and_the_record_says_how_far(pair_maps, tmp_path,
                                                                                            monkeypatch):
    from neurhal_loc.estimators import nre as nre_estimator

    ds, maps = pair_maps
    _, agreed = localized(ds, maps, tmp_path / "agree.txt")
    apart = agreed["argmax_agreement"]
    monkeypatch.setattr(nre_estimator, "ARGMAX_AGREEMENT_M", apart["m"] / 2)  # the same two poses, a tighter tolerance
    pose, record = localized(ds, maps, tmp_path / "tight.txt")
    assert pose is None and record["status"] == "failed" and "rejected_pose" in record
    said = re.search(r"LO-RANSAC on the argmax lands ([0-9.]+) m, ([0-9.]+) deg from it \(agreement needs ([0-9.]+) m",
                     record["reason"])
    assert said, record["reason"]
    assert abs(float(said[1]) - apart["m"]) < 0.01 and abs(float(said[2]) - apart["deg"]) < 0.1
    assert abs(float(said[3]) - apart["m"] / 2) < 1e-3
