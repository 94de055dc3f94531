"""maps.h5: round trip, crash safety under SIGKILL, a single writer, settings that must match, bad pairs."""

import os
import signal
import subprocess
import sys
import time

import h5py
import numpy as np
import pytest
from click.testing import CliRunner

from neurhal_loc.cli import main
from neurhal_loc.data import load_dataset
from neurhal_loc.errors import DatasetError
from neurhal_loc.pairs import exhaustive_pairs
from neurhal_loc.stores.pairs import write_pairs
from neurhal_loc.naming import names_to_pair
from neurhal_loc.stores.maps import MapsReader, MapsWriter, sparsify

SETTINGS = {"weights_id": "abc", "model_config": {}, "gamma": 0.5, "network_size": [64, 48], "plane_size": [16, 12],
            "log_omega": float(np.log(16 * 12 + 1)), "max_cells": 40, "grid_cell": 8}


def random_nll(rng, n, log_omega):
    logits = rng.normal(0, 3, (n, 12 * 16))
    logp = logits - np.log(np.exp(logits).sum(1, keepdims=True))
    return (-logp).reshape(n, 12, 16).astype(np.float32)


def test_round_trip_within_quantisation(tmp_path):
    rng = np.random.default_rng(0)
    nll = random_nll(rng, 5, SETTINGS["log_omega"])
    kps, depth, K_C = rng.uniform(0, 60, (5, 2)), rng.uniform(1, 3, 5), np.eye(3) * 0.125
    with MapsWriter(tmp_path / "m.h5", SETTINGS) as store:
        store.write("seq/q1.png", "seq/r1.png", kps, depth, K_C, nll)
    with MapsReader(tmp_path / "m.h5") as reader:
        assert reader.pairs == [("seq/q1.png", "seq/r1.png")] and names_to_pair("seq/q1.png", "seq/r1.png") in reader.index
        pm = reader.read("seq/q1.png", "seq/r1.png")
    np.testing.assert_allclose(pm.keypoints, kps, atol=1e-4)
    np.testing.assert_allclose(pm.K_C, K_C)
    dense = pm.dense_nll()
    log_omega = SETTINGS["log_omega"]
    truncated = np.minimum(nll, log_omega)
    # the 40 most likely cells of each map come back within half a quantisation step; the rest read ln|Omega|
    for n in range(5):
        top = np.argsort(nll[n].ravel())[:40]
        kept = top[nll[n].ravel()[top] < log_omega]
        np.testing.assert_allclose(dense[n].ravel()[kept], truncated[n].ravel()[kept], atol=log_omega / 510 + 1e-6)
        rest = np.setdiff1d(np.arange(12 * 16), kept)
        assert np.all(dense[n].ravel()[rest] == pytest.approx(log_omega))


def test_sparsify_keeps_only_cells_below_the_truncation():
    log_omega = np.log(101.0)
    nll = np.full((1, 10, 10), 10.0, np.float32)
    nll[0, 2, 3], nll[0, 5, 5] = 0.5, 2.0
    idx, vals = sparsify(nll, log_omega, max_cells=50)
    assert idx[0].tolist() == [23, 55] and vals[0][0] < vals[0][1]


def test_cells_that_round_to_the_truncation_are_not_stored():
    """A cell within half a quantisation step of ln|Omega| reads back as ln|Omega|, as a cell not stored does:
    storing it would cost 5 bytes and change nothing NRE reads."""
    log_omega = np.log(101.0)
    step = log_omega / 255
    nll = np.full((1, 10, 10), log_omega - 0.4 * step, np.float32)  # rounds to 255
    nll[0, 1, 1], nll[0, 4, 4] = log_omega - 0.6 * step, 1.0  # rounds to 254; well below
    idx, vals = sparsify(nll, log_omega, max_cells=100)
    assert idx[0].tolist() == [44, 11] and vals[0].tolist() == [round(1.0 / step), 254]


def test_a_flat_map_cut_short_keeps_no_cells():
    """A keypoint that pruning let go has a map flat over the image: its first cells by rank are an arbitrary few of
    many equal ones (ties: the image's top rows), which would read back as more likely than the rest. Stored, it
    keeps none; a flat map stored whole, or a peaked one with a plateau behind its peak, keeps its cells."""
    log_omega = np.log(101.0)
    flat = np.full((1, 10, 10), log_omega - 0.5, np.float32)
    idx, _ = sparsify(flat, log_omega, max_cells=40)
    assert idx[0].size == 0
    idx, _ = sparsify(flat, log_omega, max_cells=100)
    assert idx[0].size == 100
    peaked = flat.copy()
    peaked[0, 3, 3] = 1.0
    idx, _ = sparsify(peaked, log_omega, max_cells=40)
    assert idx[0].size == 40 and idx[0][0] == 33
    split = flat.copy()
    split[0, 0, :2] = 0.700, 0.705  # a peak across two cells that quantise alike is no flat map
    idx, _ = sparsify(split, log_omega, max_cells=2)
    assert idx[0].tolist() == [0, 1]


def test_a_store_written_pair_by_pair_stays_near_the_size_of_its_data(tmp_path):
    """Every pair is flushed as it is written; a compressed chunk that grows moves and leaves its old place unused.
    With the store's chunk sizes that costs less than its data: 200 pairs of 500 keypoints with 20 cells each."""
    rng = np.random.default_rng(3)
    settings = {**SETTINGS, "max_cells": 20}
    with MapsWriter(tmp_path / "m.h5", settings) as store:
        for i in range(200):
            nll = random_nll(rng, 500, settings["log_omega"])
            store.write(f"q{i}.png", "r.png", rng.uniform(0, 60, (500, 2)), rng.uniform(1, 3, 500), np.eye(3), nll)
    with h5py.File(tmp_path / "m.h5", "r") as f:
        data = sum(f[name].id.get_storage_size() for name in f)
    assert os.path.getsize(tmp_path / "m.h5") < 2 * data  # 4.5x with chunks of 65,536 cells and 4,096 keypoints


def test_second_writer_and_other_settings_are_refused(tmp_path):
    path = tmp_path / "m.h5"
    with MapsWriter(path, SETTINGS):
        with pytest.raises(DatasetError, match="is being written by another process"):
            MapsWriter(path, SETTINGS)
    with pytest.raises(DatasetError, match="other settings.*gamma"):
        MapsWriter(path, {**SETTINGS, "gamma": 0.25})
    with pytest.raises(DatasetError, match="other settings.*weights_id"):
        MapsWriter(path, {**SETTINGS, "weights_id": "other"})


def run_match(args, **kw):
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    return subprocess.Popen([sys.executable, "-m", "neurhal_loc.cli", "match", *args], env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, **kw)


@pytest.mark.parametrize("executor", ["local", "ray"])
def test_sigkill_mid_run_then_resume_loses_and_doubles_nothing(small_scene_dir, tiny_weights, tmp_path, executor):
    if executor == "ray":
        pytest.importorskip("ray", reason="Ray is the distributed extra: pip install 'neurhal-loc[distributed]'")
    ds = load_dataset(small_scene_dir)
    names = ds.names[:6]
    pairs = exhaustive_pairs(names, names)  # 30 pairs
    pairs_file = write_pairs(tmp_path / "pairs.txt", pairs)
    out = tmp_path / "maps.h5"
    args = ["--dataset", str(small_scene_dir), "--pairs", str(pairs_file), "--output", str(out),
            "--weights", str(tiny_weights), "--resize", "96x72", "--executor", executor]
    proc = run_match(args)
    deadline = time.time() + 120
    done_before_kill = 0
    while time.time() < deadline and proc.poll() is None:
        if out.exists():
            try:
                with MapsReader(out) as r:
                    done_before_kill = len(r)
            except (DatasetError, OSError):
                pass
        if done_before_kill >= 4:
            break
        time.sleep(0.05)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    assert 4 <= done_before_kill < len(pairs)
    with MapsReader(out) as r:  # the killed store opens and holds what was committed
        survived = r.pairs
        first = r.read(*survived[0]).dense_nll()
    assert len(survived) >= done_before_kill

    resumed = run_match(args)
    output, _ = resumed.communicate(timeout=300)
    assert resumed.returncode == 0, output
    assert f"{len(survived)} already in" in " ".join(output.split())
    with h5py.File(out, "r") as f:  # a plain open works once the run finished
        assert f["pairs"].shape[0] == len(pairs)
    with MapsReader(out) as r:
        assert sorted(r.pairs) == sorted(pairs)  # none lost, none doubled
        np.testing.assert_array_equal(r.read(*survived[0]).dense_nll(), first)


def test_bad_pairs_are_reported_and_skipped(small_scene_dir, tiny_weights, tmp_path):
    import shutil

    scene = tmp_path / "room"
    shutil.copytree(small_scene_dir, scene)
    ds = load_dataset(scene)
    a, b, c = ds.names[:3]
    (scene / "frame-000002.color.png").write_bytes((scene / "frame-000002.color.png").read_bytes()[:300])
    import cv2

    cv2.imwrite(str(scene / "frame-000003.depth.png"), np.zeros((120, 160), np.uint16))  # all depth invalid
    d = ds.names[3]
    pairs_file = write_pairs(tmp_path / "pairs.txt", [(a, b), (a, "nope.png"), (a, c), (b, a), (a, d)])
    out = tmp_path / "maps.h5"
    result = CliRunner().invoke(main, ["match", "--dataset", str(scene), "--pairs", str(pairs_file), "--output", str(out),
                                       "--weights", str(tiny_weights), "--resize", "96x72"])
    assert result.exit_code == 0, result.output
    text = " ".join(result.output.split())
    assert "2 pairs matched" in text and "3 failed" in text
    assert "nope.png is not in the dataset" in text and "unreadable image" in text
    assert "no valid depth at any keypoint" in text
    with MapsReader(out) as r:
        assert sorted(r.pairs) == sorted([(a, b), (b, a)])


def test_disk_full_stops_the_batch_and_keeps_what_was_stored(small_scene_dir, tiny_weights, tmp_path, monkeypatch):
    from neurhal_loc.errors import StoreWriteError
    from neurhal_loc.matching import MatchOptions, match_pairs

    ds = load_dataset(small_scene_dir)
    pairs = exhaustive_pairs(ds.names[:3], ds.names[:3])  # 6 pairs
    real_append = MapsWriter._append
    calls = {"n": 0}

    def append_until_full(self, *args):
        calls["n"] += 1
        if calls["n"] == 3:
            raise OSError(28, "No space left on device")  # what h5py raises on ENOSPC
        return real_append(self, *args)

    monkeypatch.setattr(MapsWriter, "_append", append_until_full)
    out = tmp_path / "maps.h5"
    with pytest.raises(StoreWriteError, match="No space left on device.*2 pairs stored before are safe"):
        match_pairs(ds, ds, pairs, out, MatchOptions(weights=tiny_weights, network_size=(96, 72)))
    monkeypatch.setattr(MapsWriter, "_append", real_append)
    with MapsReader(out) as r:
        assert len(r) == 2
    summary = match_pairs(ds, ds, pairs, out,
                          MatchOptions(weights=tiny_weights, network_size=(96, 72)))  # space is back: resume
    assert summary.skipped == 2 and summary.done == 4
