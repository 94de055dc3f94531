"""Shared fixtures: the real data in ../shared/data (read in place) and small synthetic scenes."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

from neurhal_loc.data.synthetic import SceneConfig, SyntheticScene

REPO = Path(__file__).resolve().parents[1]
SHARED_DATA = Path(os.environ.get("NEURHAL_SHARED_DATA", REPO.parent / "shared" / "data"))
# CI sets this so that missing real data fails instead of silently skipping the real-data tests.
REQUIRE_SHARED = os.environ.get("NEURHAL_REQUIRE_SHARED") == "1"


def _shared(name: str) -> Path:
    path = SHARED_DATA / name
    if not path.is_dir():
        message = f"real data {path} is absent (set NEURHAL_SHARED_DATA to its folder)"
        if REQUIRE_SHARED:
            pytest.fail(message + " and NEURHAL_REQUIRE_SHARED=1")
        pytest.skip(message)
    return path


@pytest.fixture(scope="session")
def hololens_dir() -> Path:
    """187 real frames, DeepVideoMVS layout."""
    return _shared("hololens_dvmvs")


@pytest.fixture(scope="session")
def sun3d_dir() -> Path:
    """Two real 50-frame SUN3D fragments, 7-Scenes layout."""
    return _shared("sun3d_3dmatch_fragments")


SMALL_SCENE = SceneConfig(frames=24, width=160, height=120)


@pytest.fixture(scope="session")
def small_scene() -> SyntheticScene:
    return SyntheticScene.generate(seed=3, config=SMALL_SCENE)


@pytest.fixture(scope="session")
def small_scene_dir(small_scene, tmp_path_factory) -> Path:
    """The small scene written in the 7-Scenes layout (read-only by convention: copy to modify)."""
    return small_scene.write(tmp_path_factory.mktemp("scene") / "room")


@pytest.fixture(scope="session")
def tiny_weights(tmp_path_factory) -> Path:
    """An untrained tiny NeurHal checkpoint: real network code, seconds per pair."""
    import torch

    from neurhal_loc.model.paper import PaperConfig, PaperNeurHal
    from neurhal_loc.train.config import TrainConfig
    from neurhal_loc.train.loop import save_checkpoint

    torch.manual_seed(0)
    model = PaperNeurHal(PaperConfig(dim=32, cross_layers=1, pe_widths=(16, 32)))
    path = tmp_path_factory.mktemp("weights") / "tiny.pt"
    save_checkpoint(path, model, None, {"step": 0}, TrainConfig(model=model.config))
    return path
