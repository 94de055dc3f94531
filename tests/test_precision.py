"""bfloat16 autocast: chosen only where the hardware runs it natively, and the maps it gives are the
float32 maps to within rounding (float32 maps, same peaks)."""

import pytest
import torch

from neurhal_loc.data import load_dataset
from neurhal_loc.model.precision import autocast, cpu_has_native_bf16, resolve_precision
from neurhal_loc.model.weights import SHIPPED, load_model
from neurhal_loc.train.data import PairSource, build_sample, collate


def test_native_bf16_is_read_from_the_cpu_flags(tmp_path):
    with_amx = tmp_path / "amx"
    with_amx.write_text("processor : 0\nflags : fpu sse avx2 avx512f amx_bf16 amx_tile\n")
    with_avx512_bf16 = tmp_path / "avx512"
    with_avx512_bf16.write_text("flags\t\t: fpu avx512f avx512_bf16\n")
    without = tmp_path / "plain"
    without.write_text("flags : fpu sse avx2 avx512f avx512bw\n")
    assert cpu_has_native_bf16(str(with_amx)) and cpu_has_native_bf16(str(with_avx512_bf16))
    assert not cpu_has_native_bf16(str(without))
    assert not cpu_has_native_bf16(str(tmp_path / "missing"))


def test_resolve_precision():
    assert resolve_precision("fp32", "cpu") == "fp32" and resolve_precision("bf16", "cpu") == "bf16"
    assert resolve_precision("auto", "cpu") == ("bf16" if cpu_has_native_bf16() else "fp32")
    with pytest.raises(ValueError, match="fp16"):
        resolve_precision("fp16", "cpu")


@pytest.mark.skipif(not SHIPPED.is_file(), reason=f"no shipped weights at {SHIPPED}")
def test_bf16_maps_are_the_fp32_maps_within_rounding(small_scene_dir):
    import numpy as np

    model, _ = load_model()
    size = (256, 192)
    plane = model.plane(size)
    source = PairSource(load_dataset(small_scene_dir), (0.1, 0.9))
    i, j = source.pairs[0]
    sample = build_sample(source.frames[i], source.frames[j], size, plane, 96, np.random.default_rng(0))
    batch = collate([sample])
    maps = {}
    with torch.no_grad():
        for precision in ("fp32", "bf16"):
            with autocast(precision, "cpu"):
                maps[precision] = model(batch["source"], batch["target"], batch["keypoints"])[0].flatten(1)
    assert maps["bf16"].dtype == torch.float32  # the maps' head stays float32
    p = maps["fp32"].exp()
    kl = (p * (maps["fp32"] - maps["bf16"])).sum(-1)
    # nats: max 0.0004, 0.0008 and 0.0007 with the stage-1, 2 and 3 weights; with the evidence gate a few
    # keypoints' gate moves when bfloat16 rounding flips their nearest neighbour between two near-equal
    # cells (the mutual-match flag is 0 or 1): max 0.045 on this pair, the rest as before. The lighterglue
    # head (stage 7) runs in float32 on the bfloat16 trunk's features; its peaks are one cell wide, so the
    # rounding moves more mass: max 0.044, 95th percentile 0.013, median 0.0009, 93% of the peaks the same
    assert kl.max() < 0.1, kl.max()
    assert torch.quantile(kl, 0.95) < 0.02, torch.quantile(kl, 0.95)
    assert torch.quantile(kl, 0.5) < 0.002, torch.quantile(kl, 0.5)
    same_peak = maps["fp32"].argmax(-1) == maps["bf16"].argmax(-1)
    assert same_peak.float().mean() > 0.8
