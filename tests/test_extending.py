"""A matcher and an estimator added from outside the package, one class and one registry line each, run through
match, localize and evaluate: docs/extending.md's example as written."""

import re
from pathlib import Path

import pytest

from neurhal_loc.errors import UsageError
from neurhal_loc.estimators import ESTIMATORS
from neurhal_loc.matchers import MATCHERS

EXTENDING = Path(__file__).resolve().parents[1] / "docs" / "extending.md"


@pytest.fixture
def registries():
    """The registries as shipped after the test: what the example registers does not leak into other tests."""
    matchers, estimators = dict(MATCHERS), dict(ESTIMATORS)
    yield
    MATCHERS.clear(), MATCHERS.update(matchers)
    ESTIMATORS.clear(), ESTIMATORS.update(estimators)


def test_the_extending_example_runs_as_written(tmp_path, monkeypatch, capsys, registries):
    code = re.search(r"```python\n(.*?)```", EXTENDING.read_text(), re.S).group(1)
    monkeypatch.chdir(tmp_path)
    exec(compile(code, str(EXTENDING), "exec"), {})
    posed, recall = capsys.readouterr().out.strip().splitlines()[-1].split()
    assert int(posed) >= 5 and float(recall) >= 50.0  # ORB + PnP poses a textured synthetic room's pairs
    assert (tmp_path / "orb-features.h5").is_file() and (tmp_path / "report" / "report.md").is_file()
    assert "orb" in MATCHERS and "opencv-pnp" in ESTIMATORS

    from neurhal_loc import LocalizeOptions, load_dataset, localize, read_pairs

    scene = load_dataset(tmp_path / "scene")
    with pytest.raises(UsageError, match="opencv-pnp estimator uses no maps"):  # what its class says it takes
        localize(scene, scene, read_pairs("pairs.txt"), "x.txt", LocalizeOptions("opencv-pnp", maps="m.h5", matches="orb.h5"))
    with pytest.raises(UsageError, match="estimator opencv-pnp needs --matches$"):
        localize(scene, scene, read_pairs("pairs.txt"), "x.txt", LocalizeOptions("opencv-pnp"))


def test_an_unknown_name_lists_the_registered_ones(small_scene_dir, tmp_path):
    from neurhal_loc import LocalizeOptions, MatchOptions, load_dataset, localize, match

    scene = load_dataset(small_scene_dir)
    pairs = [(scene.frames[0].name, scene.frames[1].name)]
    with pytest.raises(UsageError, match="unknown estimator 'pnp'; known: nre, auto, lo-ransac, identity"):
        localize(scene, scene, pairs, tmp_path / "r.txt", LocalizeOptions("pnp", matches=tmp_path / "m.h5"))
    with pytest.raises(UsageError, match="unknown matcher 'orb'; known: sift, xfeat, disk-lightglue"):
        match(scene, scene, pairs, tmp_path / "m.h5", MatchOptions(method="orb"))
    assert not (tmp_path / "r.txt").exists() and not (tmp_path / "m.h5").exists()
