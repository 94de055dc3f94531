"""The shipped file's maps on one fixed real pair are those it gave before the model package's registry
(tests/data/shipped-maps-hololens-00193-00215.npz, made with commit 4a1f4b7's code at 384x288 in float32): the
same weights id, each keypoint's 32 most likely cells and their log-probabilities, and its visibility."""

from pathlib import Path

import numpy as np
import torch

from neurhal_loc.data import load_dataset
from neurhal_loc.matching import image_tensor
from neurhal_loc.model.weights import load_model

FIXTURE = Path(__file__).resolve().parent / "data" / "shipped-maps-hololens-00193-00215.npz"


def test_the_shipped_weights_give_the_maps_they_gave_before_the_registry(hololens_dir):
    expected = np.load(FIXTURE)
    model, meta = load_model()
    assert meta["weights_id"] == str(expected["weights_id"]) and meta["architecture"] == "xfeat-lighterglue"
    ds = load_dataset(hololens_dir)
    size = (384, 288)
    source, target = image_tensor(ds["images/00193.png"], size, "cpu"), image_tensor(ds["images/00215.png"], size, "cpu")
    with torch.no_grad():
        maps, visibility = model.maps_and_visibility(source, target, torch.from_numpy(expected["keypoints"])[None])
    flat = maps.flatten(2)[0].numpy()
    assert flat.shape == (64, int(expected["plane_cells"]))
    # read at the stored cells (ties in the ranking may swap between CPUs; the values may not move)
    np.testing.assert_allclose(np.take_along_axis(flat, expected["top_cells"], 1), expected["top_logp"], atol=2e-3)
    np.testing.assert_allclose(visibility[0].numpy(), expected["visibility_logit"], atol=2e-3)
    top = np.argsort(-flat, 1)[:, :32]
    assert np.mean([len(set(a) & set(b)) / 32 for a, b in zip(top, expected["top_cells"])]) > 0.97
