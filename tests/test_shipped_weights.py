"""The weights shipped in the package: they load by default and beat the uniform map and the random
prediction on identified keypoints of a synthetic scene never seen in training or validation."""

import pytest

from neurhal_loc.data import load_dataset
from neurhal_loc.data.synthetic import SceneConfig, SyntheticScene
from neurhal_loc.model.validation import validate_on_dataset
from neurhal_loc.model.weights import SHIPPED, load_model, weights_network_size


@pytest.mark.skipif(not SHIPPED.is_file(), reason=f"no shipped weights at {SHIPPED}")
def test_shipped_weights_beat_uniform_and_random_on_an_unseen_scene(tmp_path):
    model, meta = load_model()
    # the calibration of the lighterglue head trained at 384x288
    assert tuple(meta["image_size"]) == (384, 288)
    scene = SyntheticScene.generate(424242, SceneConfig(frames=16, width=256, height=192)).write(tmp_path / "room")
    figures = validate_on_dataset(model, load_dataset(scene), (256, 192), pairs=6, overlap=(0.1, 0.6), seed=1)
    identified = figures["tasks"]["identified"]
    assert identified["keypoints"] > 100
    assert identified["nre_mean"] < identified["uniform_nre"] - 0.5
    assert identified["argmax_px_median"] < 0.5 * identified["random_px_mean"]


@pytest.mark.skipif(not SHIPPED.is_file(), reason=f"no shipped weights at {SHIPPED}")
def test_shipped_weights_on_real_frames_never_trained_on(hololens_dir):
    """The second half of the HoloLens walk (never trained on; pairs at most 15 frames apart, whose
    poses agree with their images), at the size match runs the weights at: identified keypoints far
    better than uniform, outpainted ones not worse than uniform, and the maps' argmax more often right
    than the trunk's own nearest neighbour (LighterGlue's layers over the same XFeat features)."""
    model, meta = load_model()
    assert meta["architecture"] == "xfeat-lighterglue"
    # calibrated thresholds travel with the weights: NRE's confident share, its count and support share off
    defaults = meta["localize_defaults"]
    assert defaults["min_confident_share"] > 0 and defaults["min_confident_support"] == defaults["min_support_fraction"] == 0
    # and the weight of the unpeaked maps' NLL the share was calibrated with (pose/nre.py hallucination_weight)
    assert 0 < defaults["hallucination_weight"] < 1
    # and the network height they were calibrated at, which match uses by default, never above an image's own:
    # the walk's 540x360 frames at their own height
    assert defaults["calibration"]["network_height"] == meta["network_height"] == 480
    size = weights_network_size(meta, load_dataset(hololens_dir).frames[0].image_size)
    assert size == (544, 360)
    figures = validate_on_dataset(model, load_dataset(hololens_dir), size, pairs=16, overlap=(0.02, 0.7), seed=2,
                                  precision="fp32", time_range=(0.5, 1.0), max_frame_gap=15)
    identified, outpainted = figures["tasks"]["identified"], figures["tasks"]["outpainted"]
    # 4.27 against 9.40 here at 544x360 (5.19 against 8.96 at 432x288)
    assert identified["nre_mean"] < identified["uniform_nre"] - 3.0
    # weak: 9.38 against 9.40 here; the network's maps do not outpaint (model card, "Stage 7")
    assert outpainted["nre_mean"] <= outpainted["uniform_nre"]
    # the same maps outpainted by each pair's own motion (model/outpainting.py, a fit on 11 of the 16 pairs):
    # 6.97 against 9.40, argmax median 47 px against a random prediction's 461 px
    by_motion = figures["outpainted_maps"]["tasks"]["outpainted"]
    assert by_motion["nre_mean"] < outpainted["uniform_nre"] - 1.0
    assert by_motion["argmax_px_median"] < by_motion["random_px_mean"] / 3
    # 0.604 against 0.286 here (0.433 against 0.317 at 432x288; at 288x192 only 0.334 against 0.311)
    assert identified["within_cell_share"] >= figures["nearest_neighbour"]["identified"]["within_cell_share"] + 0.05
