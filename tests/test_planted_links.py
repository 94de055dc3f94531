"""Nothing followed (issue 32 item 1): a symbolic link planted where a text output's temporary file or a store's
recovery file goes is removed (the link itself, never its target) and the file created anew beside it; the
link's target stays byte for byte what it was. Real links, real files, a real killed writer process."""

import os
import subprocess
import sys
import textwrap

import h5py
import numpy as np
import pytest
from click.testing import CliRunner

from neurhal_loc.cli import main
from neurhal_loc.errors import DatasetError
from neurhal_loc.stores.maps import MapsReader, MapsWriter
from neurhal_loc.stores.newfile import create_new
from neurhal_loc.stores.pairs import read_pairs, write_pairs

from .test_maps_store import SETTINGS, random_nll

STORE_SETTINGS = {**SETTINGS, "precision": "fp32", "device_kind": "cpu", "rotation_search": False}
SENTINEL = b"precious: a file the link points at\nwith no newline at its end"


@pytest.fixture
def sentinel(tmp_path):
    path = tmp_path / "precious.txt"
    path.write_bytes(SENTINEL)
    return path


@pytest.fixture
def hdf5_sentinel(tmp_path):
    """A victim that is itself an HDF5 file, which h5py would happily open and write into."""
    path = tmp_path / "precious.h5"
    with h5py.File(path, "w") as f:
        f["keep"] = np.arange(3)
    return path, path.read_bytes()


def plant(link, target):
    link.parent.mkdir(parents=True, exist_ok=True)
    os.symlink(target, link)
    return link


def assert_not_followed(link, sentinel, original=SENTINEL):
    assert sentinel.read_bytes() == original
    assert not link.is_symlink()  # removed, the file of ours renamed away (or standing there, ours)


def invoke(*args):
    r = CliRunner().invoke(main, [str(a) for a in args])
    assert r.exit_code == 0, r.output
    return r


@pytest.fixture
def few_pairs(small_scene_dir, tmp_path):
    return write_pairs(tmp_path / "few.txt", [("frame-000002.color.png", "frame-000000.color.png"),
                                              ("frame-000003.color.png", "frame-000001.color.png")])


def test_a_pairs_file_partial_that_is_a_link_is_not_followed(small_scene_dir, sentinel, tmp_path):
    pairs = tmp_path / "P.txt"
    link = plant(tmp_path / "P.txt.partial", sentinel)
    invoke("pairs", "exhaustive", "--dataset", small_scene_dir, "--frame-step", 8, "--output", pairs)
    assert len(read_pairs(pairs)) == 6
    assert_not_followed(link, sentinel)


def test_a_folder_where_a_temporary_file_goes_is_one_line_naming_it(small_scene_dir, tmp_path):
    (tmp_path / "P.txt.partial").mkdir()
    r = CliRunner().invoke(main, ["pairs", "exhaustive", "--dataset", str(small_scene_dir), "--frame-step", "8",
                                  "--output", str(tmp_path / "P.txt")])
    text = " ".join(r.output.split())
    assert r.exit_code == 2 and "P.txt.partial: is a folder where neurhal-loc writes a temporary file" in text, r.output
    assert not (tmp_path / "P.txt").exists()


def test_localize_settings_and_evaluate_metrics_partials_that_are_links_are_not_followed(
        small_scene_dir, few_pairs, sentinel, tmp_path):
    results = tmp_path / "R.txt"
    settings_link = plant(tmp_path / "R.txt.settings.json.partial", sentinel)
    invoke("localize", "--dataset", small_scene_dir, "--pairs", few_pairs, "--output", results, "--estimator", "identity")
    assert (tmp_path / "R.txt.settings.json").read_text().startswith("{")
    assert_not_followed(settings_link, sentinel)

    report = tmp_path / "report"
    metrics_link = plant(report / "metrics.json.partial", sentinel)
    invoke("evaluate", "--dataset", small_scene_dir, "--pairs", few_pairs, "--results", f"identity={results}",
           "--output-dir", report)
    assert '"identity"' in (report / "metrics.json").read_text()
    assert_not_followed(metrics_link, sentinel)


def test_a_model_validate_output_partial_that_is_a_link_is_not_followed(small_scene_dir, tiny_weights, sentinel, tmp_path):
    output = tmp_path / "V.json"
    link = plant(tmp_path / "V.json.partial", sentinel)
    invoke("model", "validate", small_scene_dir, "--weights", tiny_weights, "--output", output, "--pair-count", 2,
           "--resize", "96x72", "--precision", "fp32")
    assert output.read_text().startswith("{")
    assert_not_followed(link, sentinel)


def _killed_maps_writer(path):
    """A real second process that commits one pair to a maps store and dies without closing it."""
    code = textwrap.dedent(f"""
        import os
        import numpy as np
        from neurhal_loc.stores.maps import MapsWriter
        from tests.test_maps_store import SETTINGS, random_nll
        from tests.test_planted_links import STORE_SETTINGS

        store = MapsWriter({str(path)!r}, STORE_SETTINGS)
        rng = np.random.default_rng(0)
        store.write("q.png", "r.png", rng.uniform(0, 60, (3, 2)), rng.uniform(1, 3, 3), np.eye(3) * 0.125,
                    random_nll(rng, 3, SETTINGS["log_omega"]))
        os._exit(0)  # as a kill: HDF5's open-for-write flag stays in the file
    """)
    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    subprocess.run([sys.executable, "-c", code], check=True, cwd=root)


def test_a_maps_recovery_file_that_is_a_link_is_not_followed(sentinel, hdf5_sentinel, tmp_path):
    for victim, original in [(sentinel, SENTINEL), hdf5_sentinel]:
        store = tmp_path / f"maps-{victim.suffix[1:]}.h5"
        _killed_maps_writer(store)
        with pytest.raises(OSError):
            h5py.File(store, "a", libver="latest").close()  # killed indeed: the resume must recover it
        link = plant(tmp_path / f"{store.name}.recover", victim)
        rng = np.random.default_rng(1)
        with MapsWriter(store, STORE_SETTINGS) as writer:  # what match does when it resumes the store
            writer.write("q2.png", "r.png", rng.uniform(0, 60, (2, 2)), rng.uniform(1, 3, 2), np.eye(3) * 0.125,
                         random_nll(rng, 2, SETTINGS["log_omega"]))
        with MapsReader(store) as reader:
            assert sorted(reader.pairs) == [("q.png", "r.png"), ("q2.png", "r.png")]
        assert_not_followed(link, victim, original)


def test_a_local_feature_partial_that_is_a_link_to_an_hdf5_file_is_not_written_through(
        small_scene_dir, few_pairs, hdf5_sentinel, tmp_path):
    victim, original = hdf5_sentinel
    base = ["match", "--dataset", small_scene_dir, "--pairs", few_pairs, "--output", tmp_path / "sift.h5", "--method", "sift"]
    invoke(*base)
    links = [plant(tmp_path / "sift.h5.partial", victim), plant(tmp_path / "sift-features.h5.partial", victim)]
    invoke(*base)  # extending the finished store: its partial files start as copies, never through the links
    for link in links:
        assert_not_followed(link, victim, original)
    with h5py.File(tmp_path / "sift.h5", "r") as f:
        assert len(f) == 2


def test_create_new_removes_a_hard_link_rather_than_truncating_its_target(sentinel, tmp_path):
    tmp = tmp_path / "out.txt.partial"
    os.link(sentinel, tmp)
    with create_new(tmp) as f:
        f.write("ours")
    assert tmp.read_text() == "ours" and sentinel.read_bytes() == SENTINEL


def test_a_lock_file_link_is_still_refused_with_one_line(tmp_path, sentinel):
    from neurhal_loc.stores.lock import OutputLock

    plant(tmp_path / "out.h5.lock", sentinel)
    with pytest.raises(DatasetError, match=r"out.h5.lock: is a symbolic link; a lock file is never followed"):
        OutputLock(tmp_path / "out.h5")
    assert sentinel.read_bytes() == SENTINEL
