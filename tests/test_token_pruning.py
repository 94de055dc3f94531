"""LightGlue's point pruning in the shipped network (model/token_pruning.py, match --prune-below): on a real
low-overlap HoloLens pair it drops tokens, leaves the confident keypoints' maps where they were, gives the pruned
keypoints uniform maps at a low visibility, and at 0 changes nothing."""

import math
from types import SimpleNamespace

import numpy as np
import pytest
import torch

from neurhal_loc.covisibility import grid_keypoints
from neurhal_loc.data import load_dataset
from neurhal_loc.geometry import pose_errors
from neurhal_loc.localization import LocalizeOptions, localize
from neurhal_loc.matching import DEFAULT_PRUNE_BELOW, MatchOptions, match_pairs, image_tensor
from neurhal_loc.model.token_pruning import layers_with_pruning
from neurhal_loc.model.weights import load_model
from neurhal_loc.pose.correspondences import map_argmax
from neurhal_loc.stores.maps import MapsReader
from neurhal_loc.stores.results import read_results

SIZE = (384, 288)
PAIR = ("images/00215.png", "images/00193.png")  # query, reference: 8% overlap


@pytest.fixture(scope="module")
def pair_inputs(hololens_dir):
    ds = load_dataset(hololens_dir)
    query, ref = ds[PAIR[0]], ds[PAIR[1]]
    points = grid_keypoints(ref.load_depth(SIZE), 8, first=4)
    keypoints = torch.from_numpy(points.astype(np.float32))[None]
    return ds, image_tensor(ref, SIZE, "cpu"), image_tensor(query, SIZE, "cpu"), keypoints


def head_outputs(model, source, target, keypoints, threshold):
    model.set_pruning(threshold)
    with torch.no_grad():
        in_image, visibility, _ = model.in_image_maps_and_visibility(source, target, keypoints)
    return in_image[0], visibility[0, :, 0]


def test_pruning_keeps_the_confident_maps_and_flattens_the_pruned_ones(pair_inputs):
    _, source, target, keypoints = pair_inputs
    model, _ = load_model()
    full, full_visibility = head_outputs(model, source, target, keypoints, 0.0)
    pruned, pruned_visibility = head_outputs(model, source, target, keypoints, DEFAULT_PRUNE_BELOW)
    cells = full.shape[-1]
    flat = (pruned.amax(-1) - pruned.amin(-1)) < 1e-5
    assert 0.2 < flat.float().mean() < 1.0  # most keypoints of a pair at 8% overlap leave, not all
    np.testing.assert_allclose(pruned[flat].exp().sum(-1).numpy(), 1.0, atol=1e-4)
    assert torch.allclose(pruned[flat][:, 0], torch.tensor(-math.log(cells)), atol=1e-5)
    assert (torch.sigmoid(pruned_visibility[flat]) < 0.1).all()
    # the keypoints the full network places with confidence (visible mass >= 0.37 on a cell) stay where they were
    confident = (full + torch.nn.functional.logsigmoid(full_visibility)[:, None]).amax(-1) > math.log(0.37)
    assert confident.sum() >= 20
    kept = confident & ~flat
    assert kept.float().mean() > 0.85 * confident.float().mean()
    assert (full[kept].argmax(-1) == pruned[kept].argmax(-1)).float().mean() > 0.95


def test_pruning_drops_tokens_and_at_zero_changes_nothing(pair_inputs):
    _, source, target, keypoints = pair_inputs
    model, _ = load_model()
    head = model.head
    full = head_outputs(model, source, target, keypoints, 0.0)
    # the default network (no set_pruning) gives exactly the maps of threshold 0
    fresh, _ = load_model()
    with torch.no_grad():
        unset = fresh.in_image_maps_and_visibility(source, target, keypoints)
    assert torch.equal(unset[0][0], full[0]) and torch.equal(unset[1][0, :, 0], full[1])
    torch.manual_seed(0)
    with torch.no_grad():
        _, trunk_T = model.pair_trunk_features(source, target)
        x0 = head.input_proj(torch.nn.functional.normalize(torch.randn(1, keypoints.shape[1], 64), dim=-1))
        x1 = head.input_proj(torch.nn.functional.normalize(trunk_T.flatten(2).transpose(1, 2), dim=-1))
        e0 = head.posenc(keypoints / 200 - 1)
        e1 = head.posenc(torch.rand(1, x1.shape[1], 2) * 2 - 1)
        _, _, kept = layers_with_pruning(head.layers, head.pruning_heads, 0.5, x0, x1, e0, e1)
    assert len(kept.first) < keypoints.shape[1] and len(kept.second) < x1.shape[1]
    assert torch.isinf(kept.first_left_at[kept.first]).all()
    left = torch.ones(keypoints.shape[1], dtype=torch.bool)
    left[kept.first] = False
    assert (kept.first_left_at[left] < 0.0).all()  # each left with a matchability logit below logit(0.5) = 0


def test_match_records_the_pruning_it_ran_with(pair_inputs, tmp_path):
    ds = pair_inputs[0]
    for threshold in (0.0, DEFAULT_PRUNE_BELOW):
        out = tmp_path / f"maps-{threshold}.h5"
        match_pairs(ds, ds, [PAIR], out, MatchOptions(network_size=SIZE, precision="fp32", prune_below=threshold,
                                                      rotation_search=False))
        with MapsReader(out) as store:
            assert store.attrs["prune_below"] == threshold


def test_lo_ransac_on_pruned_maps_reads_no_argmax_from_the_pruned_keypoints(pair_inputs, tmp_path):
    """A pruned keypoint's map is flat over the image and has no argmax. Read as the cell its top-k's ties put first
    (the same for every such keypoint of a pair), they gave LO-RANSAC one degenerate pose that fits them all (on
    the HoloLens half 28 of 91 queries posed millions of metres away). match stores such a map with no cells; a
    store from before holds its first cells by rank, all equal, and those have no argmax either."""
    ds = pair_inputs[0]
    out = tmp_path / "maps.h5"
    match_pairs(ds, ds, [PAIR], out, MatchOptions(network_size=SIZE, precision="fp32", rotation_search=False))
    with MapsReader(out) as store:
        assert store.attrs["prune_below"] == DEFAULT_PRUNE_BELOW
        pair = store.read(*PAIR)
    stored = np.array([len(i) > 0 for i in pair.cells_index])
    assert 0.2 < (~stored).mean() < 1.0
    assert not any(len(nll) > 1 and nll[-1] == nll[0] for nll in pair.cells_nll)  # no flat map is stored cut short
    best = map_argmax(pair)
    assert (best[~stored] == -1).all() and (best[stored] >= 0).all()
    before = SimpleNamespace(cells_index=[np.array([7]), np.array([3, 4]), np.array([], np.int64)],
                             cells_nll=[np.array([0.1]), np.array([2.0, 2.0]), np.array([])])
    assert map_argmax(before).tolist() == [7, -1, -1]  # a single stored cell is a peak, not a tie
    results = tmp_path / "argmax.txt"
    localize(ds, ds, [PAIR], results, LocalizeOptions("lo-ransac", maps=out))
    rotation_deg, translation_m = pose_errors(read_results(results)[PAIR[0]], ds[PAIR[0]].cam_from_world)
    assert rotation_deg < 20 and translation_m < 1.5, (rotation_deg, translation_m)
