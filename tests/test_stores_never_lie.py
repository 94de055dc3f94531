"""Stores and inputs that never lie (issue 16): files a user hands in never run code, one writer per
output (real second processes), a resume with other settings is refused naming the setting, a query
skipped for a missing input is tried again, and a damaged partial file never costs finished work."""

import json
import os
import signal
import subprocess
import sys
import textwrap
from pathlib import Path

import h5py
import numpy as np
import pytest
import torch
from click.testing import CliRunner

from neurhal_loc.cli import main
from neurhal_loc.errors import DatasetError, OtherSettingsError
from neurhal_loc.localization import LocalizeOptions, localize
from neurhal_loc.stores.matches import read_keypoints
from neurhal_loc.naming import lock_path, records_path
from neurhal_loc.stores.results import read_results

from .test_pose import write_oracle_store


class _WritesMarker:
    """Unpickling this creates the marker file: proof that a loader ran code from the file."""

    def __init__(self, marker):
        self.marker = str(marker)

    def __reduce__(self):
        return (open, (self.marker, "w"))


@pytest.fixture
def pairs_file(small_scene_dir, tmp_path):
    pairs = tmp_path / "pairs.txt"
    r = CliRunner().invoke(main, ["pairs", "overlap", "--dataset", str(small_scene_dir), "--total", "4", "--bins",
                                  "0.1,0.4,0.8", "--output", str(pairs)])
    assert r.exit_code == 0, r.output
    return pairs


def test_crafted_weights_never_run_code(small_scene_dir, pairs_file, tmp_path):
    marker, weights = tmp_path / "ran", tmp_path / "evil.pt"
    torch.save({"model": _WritesMarker(marker), "model_config": {}}, weights)
    r = CliRunner().invoke(main, ["match", "--dataset", str(small_scene_dir), "--pairs", str(pairs_file), "--output",
                                  str(tmp_path / "maps.h5"), "--weights", str(weights)])
    text = " ".join(r.output.split())  # the console wraps the message at its width, after a long tmp path
    assert r.exit_code == 2 and "not a NeurHal checkpoint" in text and "Python objects" in text, r.output
    assert not marker.exists()


@pytest.mark.parametrize("kind, says", [("random", ": not a file torch.save writes"),
                                        ("hdf5", ": not a file torch.save writes (it is an HDF5 file: a maps or matches store?)"),
                                        ("empty", ": the file is empty"),
                                        ("cut", " (RuntimeError: ")])
def test_weights_that_are_no_torch_file_are_named_so(kind, says, small_scene_dir, pairs_file, tmp_path):
    """Another file given as --weights (a maps store, noise, nothing) is named for what it is, not as a checkpoint
    holding Python objects (torch's weights-only loader says the same of all); a checkpoint cut short is left to
    torch's reader, which names what is missing."""
    weights = tmp_path / "w.pt"
    if kind == "hdf5":
        with h5py.File(weights, "w") as f:
            f["x"] = np.arange(3)
    elif kind == "empty":
        weights.write_bytes(b"")
    elif kind == "cut":  # a checkpoint copied in part: torch's own reader names what is missing
        torch.save({"model": {"w": torch.zeros(1000)}}, weights)
        weights.write_bytes(weights.read_bytes()[: weights.stat().st_size // 2])
    else:
        weights.write_bytes(np.random.default_rng(0).bytes(1000))
    r = CliRunner().invoke(main, ["match", "--dataset", str(small_scene_dir), "--pairs", str(pairs_file), "--output",
                                  str(tmp_path / "maps.h5"), "--weights", str(weights)])
    text = " ".join(r.output.split())
    assert r.exit_code == 2 and f"not a NeurHal checkpoint{says}" in text and "Python objects" not in text, r.output


def test_crafted_loftr_dump_never_runs_code(small_scene_dir, pairs_file, tmp_path):
    marker, dump = tmp_path / "ran", tmp_path / "LoFTR_pred_eval.npy"
    np.save(dump, np.array([{"pair_names": ("a", "b"), "mkpts0_f": _WritesMarker(marker)}], dtype=object), allow_pickle=True)
    r = CliRunner().invoke(main, ["import", "loftr", str(dump), "--dataset", str(small_scene_dir), "--pairs",
                                  str(pairs_file), "--output", str(tmp_path / "m.h5")])
    assert r.exit_code == 2 and "is not a LoFTR dump" in r.output and "refusing to build" in r.output, r.output
    assert not marker.exists()


def test_a_lock_file_that_is_a_symlink_is_never_followed(small_scene_dir, pairs_file, tmp_path):
    victim = tmp_path / "precious.txt"
    victim.write_text("keep me")
    out = tmp_path / "sift.h5"
    os.symlink(victim, lock_path(out))
    r = CliRunner().invoke(main, ["match", "--dataset", str(small_scene_dir), "--pairs", str(pairs_file), "--output",
                                  str(out), "--method", "sift"])
    assert r.exit_code == 2 and "symbolic link" in r.output, r.output
    assert victim.read_text() == "keep me"


def _hold_lock(output):
    """A second real process holding OUTPUT's writer lock until its stdin closes."""
    code = textwrap.dedent(f"""
        import sys
        from neurhal_loc.stores.lock import OutputLock
        lock = OutputLock({str(output)!r})
        print("held", flush=True)
        sys.stdin.read()
    """)
    proc = subprocess.Popen([sys.executable, "-c", code], stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
    assert proc.stdout.readline().strip() == "held"
    return proc


def test_a_finished_run_leaves_no_lock_file_and_a_writer_that_opened_the_removed_one_locks_the_new(
        small_scene_dir, pairs_file, tmp_path, monkeypatch):
    from neurhal_loc.stores import lock as lock_module

    out = tmp_path / "sift.h5"
    r = CliRunner().invoke(main, ["match", "--dataset", str(small_scene_dir), "--pairs", str(pairs_file), "--output",
                                  str(out), "--method", "sift"])
    assert r.exit_code == 0, r.output
    assert out.is_file() and sorted(p.name for p in tmp_path.iterdir() if p.name.endswith(".lock")) == []
    # the race a removed lock file opens: a writer opens the file, its holder ends (removing it) before the
    # writer locks it; the writer must not hold a lock on the removed file while a third locks the new one
    first = lock_module.OutputLock(out)
    opened = lock_module.open_nofollow
    calls = []

    def open_then_holder_ends(path, flags, what):
        fd = opened(path, flags, what)
        if not calls:
            first.release()  # between this writer's open and its lock
        calls.append(path)
        return fd

    monkeypatch.setattr(lock_module, "open_nofollow", open_then_holder_ends)
    second = lock_module.OutputLock(out)
    monkeypatch.setattr(lock_module, "open_nofollow", opened)
    assert len(calls) == 2 and second.path.is_file()
    with pytest.raises(DatasetError, match="being written by another process"):
        lock_module.OutputLock(out)  # the file at the path is the one the second writer holds
    second.release()
    assert not second.path.exists()


@pytest.mark.parametrize("stage", ["match", "localize"])
def test_a_second_writer_is_refused_naming_the_other_process(stage, small_scene_dir, pairs_file, tmp_path):
    out = tmp_path / ("sift.h5" if stage == "match" else "results.txt")
    holder = _hold_lock(out)
    try:
        args = ["--dataset", str(small_scene_dir), "--pairs", str(pairs_file), "--output", str(out)]
        args += ["--method", "sift"] if stage == "match" else ["--estimator", "identity"]
        r = CliRunner().invoke(main, [stage, *args])
        assert r.exit_code == 2 and f"another process (pid {holder.pid})" in r.output, r.output
    finally:
        holder.communicate("")
    assert not (tmp_path / "sift.h5.partial").exists() and not records_path(tmp_path / "results.txt").exists()
    r = CliRunner().invoke(main, [stage, *args])  # once the other process is gone, the same command runs
    assert r.exit_code == 0, r.output


def test_extending_a_local_feature_store_with_another_keypoint_budget_is_refused(small_scene_dir, pairs_file, tmp_path):
    out = tmp_path / "sift.h5"
    base = ["match", "--dataset", str(small_scene_dir), "--pairs", str(pairs_file), "--output", str(out), "--method", "sift"]
    assert CliRunner().invoke(main, base).exit_code == 0
    before = out.read_bytes()
    r = CliRunner().invoke(main, [*base, "--max-keypoints", "300"])
    assert r.exit_code == 2 and "max_keypoints 2048, this run has 300" in r.output, r.output
    assert out.read_bytes() == before


def test_resuming_localize_with_other_settings_or_references_is_refused(small_scene, small_scene_dir, tmp_path):
    from neurhal_loc.data import load_dataset
    from neurhal_loc.pairs import overlap_bin_pairs

    ds = load_dataset(small_scene_dir)
    pairs, _ = overlap_bin_pairs(ds.frames, ds.frames, total=3, bins=(0.15, 0.3, 0.45, 0.6), seed=0)
    maps = write_oracle_store(ds, pairs, tmp_path / "maps.h5")
    out = tmp_path / "results.txt"
    localize(ds, ds, pairs[:2], out, LocalizeOptions("nre", p3p_iterations=300, maps=maps))
    with pytest.raises(DatasetError, match="made with min_support = 12, this run has 20"):
        localize(ds, ds, pairs, out, LocalizeOptions("nre", p3p_iterations=300, min_support=20, maps=maps))
    other_ref = next(f.name for f in ds.frames if f.name not in (pairs[0][0], pairs[0][1]))
    # one refusal of other settings, with its advice, as every store's (errors.OtherSettingsError)
    with pytest.raises(OtherSettingsError, match=f"localized query {pairs[0][0]} against .*resuming would mix them; use "
                       "another --output"):
        localize(ds, ds, [(pairs[0][0], other_ref), *pairs[1:]], out, LocalizeOptions("nre", p3p_iterations=300, maps=maps))
    summary = localize(ds, ds, pairs, out, LocalizeOptions("nre", p3p_iterations=300, maps=maps))  # same settings
    assert summary.skipped == 2 and summary.localized + len(summary.failed) == 1
    out.unlink()
    records_path(out).unlink()  # results deleted by hand: their settings file binds nothing any more
    summary = localize(ds, ds, pairs, out, LocalizeOptions("nre", p3p_iterations=300, min_support=20, maps=maps))
    assert summary.skipped == 0 and summary.localized + len(summary.failed) == 3


def test_results_made_before_a_setting_existed_resume_with_its_old_behaviour(small_scene_dir, tmp_path):
    """A settings file written before min_confident_support existed resumes with 0 (what those runs did),
    and refuses another value."""
    from neurhal_loc.data import load_dataset
    from neurhal_loc.naming import settings_path
    from neurhal_loc.pairs import overlap_bin_pairs

    ds = load_dataset(small_scene_dir)
    pairs, _ = overlap_bin_pairs(ds.frames, ds.frames, total=3, bins=(0.15, 0.3, 0.45, 0.6), seed=0)
    maps = write_oracle_store(ds, pairs, tmp_path / "maps.h5")
    out = tmp_path / "results.txt"
    localize(ds, ds, pairs[:2], out, LocalizeOptions("nre", p3p_iterations=300, maps=maps))
    stored = json.loads(settings_path(out).read_text())
    assert stored.pop("min_confident_support") == 0
    settings_path(out).write_text(json.dumps(stored))  # as an earlier version wrote it
    with pytest.raises(DatasetError, match="made with min_confident_support = 0, this run has 5"):
        localize(ds, ds, pairs, out, LocalizeOptions("nre", p3p_iterations=300, min_confident_support=5, maps=maps))
    summary = localize(ds, ds, pairs, out, LocalizeOptions("nre", p3p_iterations=300, maps=maps))
    assert summary.skipped == 2 and summary.localized + len(summary.failed) == 1


def test_resuming_lo_ransac_is_not_refused_over_a_setting_only_nre_reads(small_scene_dir, tmp_path):
    """A lo-ransac settings file from before divide_shared_prior existed (it recorded every option, NRE's too)
    resumes: that option cannot change a lo-ransac pose. Another value of its own threshold is still refused."""
    from neurhal_loc.data import load_dataset
    from neurhal_loc.naming import settings_path
    from neurhal_loc.pairs import overlap_bin_pairs

    ds = load_dataset(small_scene_dir)
    pairs, _ = overlap_bin_pairs(ds.frames, ds.frames, total=3, bins=(0.15, 0.3, 0.45, 0.6), seed=0)
    maps = write_oracle_store(ds, pairs, tmp_path / "maps.h5")
    out = tmp_path / "results.txt"
    localize(ds, ds, pairs[:2], out, LocalizeOptions("lo-ransac", maps=maps))
    stored = json.loads(settings_path(out).read_text())
    assert "divide_shared_prior" not in stored and "p3p_iterations" not in stored
    stored.update(p3p_iterations=1000, min_support=12, map_weight=1.0)  # as an earlier version wrote it
    settings_path(out).write_text(json.dumps(stored))
    summary = localize(ds, ds, pairs, out, LocalizeOptions("lo-ransac", maps=maps, divide_shared_prior=False))
    assert summary.skipped == 2 and summary.localized + len(summary.failed) == 1
    with pytest.raises(DatasetError, match="made with ransac_min_inliers = 12, this run has 30"):
        localize(ds, ds, pairs, out, LocalizeOptions("lo-ransac", maps=maps, ransac_min_inliers=30))
    with pytest.raises(DatasetError, match="made with estimator = 'lo-ransac', this run has 'nre'"):
        localize(ds, ds, pairs, out, LocalizeOptions("nre", p3p_iterations=300, maps=maps))


def test_a_query_without_maps_yet_is_tried_again(small_scene_dir, tmp_path):
    """localize run while match has written only some pairs: the others are not final failures."""
    from neurhal_loc.data import load_dataset
    from neurhal_loc.pairs import overlap_bin_pairs

    ds = load_dataset(small_scene_dir)
    pairs, _ = overlap_bin_pairs(ds.frames, ds.frames, total=3, bins=(0.15, 0.3, 0.45, 0.6), seed=0)
    out = tmp_path / "results.txt"
    early = write_oracle_store(ds, pairs[:1], tmp_path / "maps.h5")
    first = localize(ds, ds, pairs, out, LocalizeOptions("nre", p3p_iterations=300, maps=early))
    assert len(first.failed) == 2 and all("yet" in why for why in first.failed.values())
    records = [json.loads(line) for line in records_path(out).read_text().splitlines()]
    assert sum(bool(r.get("retry")) for r in records) == 2
    (tmp_path / "maps.h5").unlink()
    write_oracle_store(ds, pairs, tmp_path / "maps.h5")  # match has finished
    second = localize(ds, ds, pairs, out, LocalizeOptions("nre", p3p_iterations=300, maps=tmp_path / "maps.h5"))
    assert second.skipped == 1 and second.localized == 2, second.failed
    assert len(read_results(out)) == 3


def test_an_unreadable_partial_never_costs_the_finished_features(small_scene_dir, pairs_file, tmp_path):
    from neurhal_loc.stores.pairs import read_pairs

    out = tmp_path / "sift.h5"
    features = tmp_path / "sift-features.h5"
    pairs = read_pairs(pairs_file)
    (tmp_path / "first.txt").write_text("".join(f"{q} {r}\n" for q, r in pairs[:2]))
    base = ["match", "--dataset", str(small_scene_dir), "--output", str(out), "--method", "sift"]
    assert CliRunner().invoke(main, [*base, "--pairs", str(tmp_path / "first.txt")]).exit_code == 0
    names = {n for p in pairs[:2] for n in p}
    (tmp_path / "sift-features.h5.partial").write_bytes(b"garbage left by a kill")  # while extending
    r = CliRunner().invoke(main, [*base, "--pairs", str(pairs_file)])
    assert r.exit_code == 0, r.output
    for name in names | {n for p in pairs for n in p}:
        assert len(read_keypoints(features, name)) > 0


# ---------------------------------------------------------------------------------------------- inputs


def test_a_truncated_jpeg_is_refused_not_decoded_grey(tmp_path):
    import cv2

    from neurhal_loc.data.io import read_color

    image = (np.random.default_rng(0).random((120, 160, 3)) * 255).astype(np.uint8)
    whole = tmp_path / "whole.jpg"
    cv2.imwrite(str(whole), image)
    assert read_color(whole).shape == (120, 160, 3)
    cut = tmp_path / "cut.jpg"
    cut.write_bytes(whole.read_bytes()[: whole.stat().st_size * 9 // 10])  # libjpeg decodes it, grey at the bottom
    with pytest.raises(DatasetError, match="cut.jpg: (truncated JPEG|unreadable image)"):
        read_color(cut)


def test_a_jpeg_with_an_exif_orientation_is_read_as_stored_at_its_header_size_with_a_warning(tmp_path, caplog):
    """A camera's JPEG tagged "turn 90 degrees" (orientation 6): decoded as stored, so its pixels, the size the
    header gives (which the intrinsics and the keypoints use) and the network's input agree; a warning says so."""
    from PIL import Image

    from neurhal_loc.data.io import read_color, read_image_size

    pixels = np.zeros((120, 160, 3), np.uint8)
    pixels[:, :80] = (255, 0, 0)  # red on the left half as stored
    exif = Image.Exif()
    exif[0x0112] = 6
    path = tmp_path / "phone.jpg"
    Image.fromarray(pixels).save(path, exif=exif, quality=95)
    with caplog.at_level("WARNING"):
        image = read_color(path)
    assert read_image_size(path) == (160, 120) and image.shape == (120, 160, 3)
    assert image[60, 20, 0] > 200 and image[60, 140, 0] < 60  # not turned: red still on the left
    assert "phone.jpg: EXIF orientation 6 is not applied" in caplog.text


def test_pairs_file_with_a_byte_order_mark_and_self_pairs(small_scene_dir, tmp_path, caplog):
    from neurhal_loc.stores.pairs import read_pairs

    names = [f.name for f in __import__("neurhal_loc.data", fromlist=["load_dataset"]).load_dataset(small_scene_dir).frames]
    path = tmp_path / "pairs.txt"
    path.write_text(f"\ufeff{names[0]} {names[1]}\n{names[2]} {names[2]}\n", encoding="utf-8")
    assert read_pairs(path) == [(names[0], names[1])]  # no BOM in the first name, the self-pair skipped
    assert "reference is the query itself (line 2)" in caplog.text
    path.write_text(f"{names[2]} {names[2]}\n")
    with pytest.raises(DatasetError, match="once pairs of a frame with itself are skipped"):
        read_pairs(path)


@pytest.mark.parametrize("option, value, message", [
    ("--grid-cell", "0", "0 is not in the range x>=1"),
    ("--max-cells", "0", "0 is not in the range x>=1"),
    ("--device", "banana", "'banana' is not a device"),
    ("--device", "cpu:3", "'cpu:3': there is one CPU device, 'cpu'"),
    ("--resize", "300x200", "not a multiple of the network stride 8: use 296x200 or 304x200"),
    # about 15 TiB for its maps (a million keypoints x a million cells): refused, not tried and killed
    ("--resize", "8000x8000", "GiB available: use a smaller --resize or a larger --grid-cell"),
])
def test_bad_match_options_are_one_line_before_any_work(option, value, message, small_scene_dir, pairs_file, tmp_path,
                                                        tiny_weights):
    out = tmp_path / "maps.h5"
    r = CliRunner().invoke(main, ["match", "--dataset", str(small_scene_dir), "--pairs", str(pairs_file), "--output",
                                  str(out), "--weights", str(tiny_weights), option, value])
    assert r.exit_code == 2 and message in " ".join(r.output.split()) and "Traceback" not in r.output, r.output
    assert not out.exists()


def test_an_output_that_is_a_folder_is_refused(small_scene_dir, pairs_file, tmp_path):
    folder = tmp_path / "results"
    folder.mkdir()
    for stage, extra in (("localize", ["--estimator", "identity"]), ("match", ["--method", "sift"])):
        r = CliRunner().invoke(main, [stage, "--dataset", str(small_scene_dir), "--pairs", str(pairs_file), "--output",
                                      str(folder), *extra])
        assert r.exit_code == 2 and "is a folder" in r.output, r.output


def test_an_unwritable_output_folder_is_refused(small_scene_dir, pairs_file, tmp_path):
    from .privileges import as_a_user

    folder = tmp_path / "ro"
    folder.mkdir()
    folder.chmod(0o500)
    done = subprocess.run([*as_a_user(), str(Path(sys.executable).parent / "neurhal-loc"), "localize", "--dataset",
                           str(small_scene_dir), "--pairs", str(pairs_file), "--output", str(folder / "r.txt"),
                           "--estimator", "identity"], capture_output=True, text=True, timeout=300)
    assert done.returncode == 2 and "is not writable" in done.stdout + done.stderr, done.stdout + done.stderr


def test_a_damaged_maps_store_is_one_line_per_pair(small_scene_dir, tmp_path):
    from neurhal_loc.data import load_dataset
    from neurhal_loc.pairs import overlap_bin_pairs

    ds = load_dataset(small_scene_dir)
    pairs, _ = overlap_bin_pairs(ds.frames, ds.frames, total=3, bins=(0.15, 0.3, 0.45, 0.6), seed=0)
    store = write_oracle_store(ds, pairs, tmp_path / "maps.h5")
    data = store.read_bytes()
    store.write_bytes(data[: len(data) * 2 // 3])  # the last pairs' cells are gone
    with pytest.raises(DatasetError, match="maps.h5: is damaged and cannot be read"):
        localize(ds, ds, pairs, tmp_path / "r.txt", LocalizeOptions("nre", p3p_iterations=300, maps=store))


@pytest.fixture
def small_disk(tmp_path):
    """A 3 MB tmpfs (root only; skipped with the reason elsewhere), unmounted after the test."""
    mount = tmp_path / "disk"
    mount.mkdir()
    r = subprocess.run(["mount", "-t", "tmpfs", "-o", "size=3m", "tmpfs", str(mount)], capture_output=True, text=True)
    if r.returncode != 0:
        pytest.skip(f"cannot mount a small tmpfs here ({r.stderr.strip() or 'mount failed'}): the disk-full test needs root")
    yield mount
    subprocess.run(["umount", str(mount)], capture_output=True)


def test_disk_full_during_match_stops_cleanly_and_resumes(small_disk, small_scene_dir, tiny_weights, tmp_path):
    """On a real full filesystem: exit 2 with one line, every pair the store lists is whole, and the same
    command finishes the store once there is room."""
    from neurhal_loc.stores.maps import MapsReader
    from neurhal_loc.stores.space import CHUNKED_MARGIN_BYTES

    pairs = tmp_path / "pairs.txt"
    r = CliRunner().invoke(main, ["pairs", "overlap", "--dataset", str(small_scene_dir), "--total", "12", "--bins",
                                  "0.1,0.5,0.9", "--output", str(pairs)])
    assert r.exit_code == 0, r.output
    out = small_disk / "maps.h5"
    command = [sys.executable, "-m", "neurhal_loc.cli", "match", "--dataset", str(small_scene_dir), "--pairs", str(pairs),
               "--output", str(out), "--weights", str(tiny_weights), "--resize", "160x120"]
    # the whole store's size, from a run with room, and the small disk filled to leave room for half of it
    whole = subprocess.run(command[:-5] + [str(tmp_path / "whole.h5")] + command[-4:], capture_output=True, text=True)
    assert whole.returncode == 0, whole.stdout + whole.stderr
    free = os.statvfs(small_disk).f_bavail * os.statvfs(small_disk).f_frsize
    room = CHUNKED_MARGIN_BYTES + (tmp_path / "whole.h5").stat().st_size // 2
    assert free > room
    (small_disk / "filler").write_bytes(bytes(free - room))
    first = subprocess.run(command, capture_output=True, text=True)
    assert first.returncode == 2 and "free space and rerun" in first.stdout + first.stderr, first.stdout + first.stderr
    assert "Traceback" not in first.stderr
    with MapsReader(out) as reader:
        stored = len(reader)
        assert 0 < stored < 12
        assert all(sum(len(i) for i in reader.read(q, ref).cells_index) > 0 for q, ref in reader.pairs)
    (small_disk / "filler").unlink()
    subprocess.run(["mount", "-o", "remount,size=64m", str(small_disk)], check=True)
    second = subprocess.run(command, capture_output=True, text=True)
    assert second.returncode == 0, second.stdout + second.stderr
    assert f"{stored} already" in " ".join(second.stdout.split())
    with MapsReader(out) as reader:
        assert len(reader) == 12


def test_a_pairs_file_is_written_whole_or_not_at_all(small_disk):
    from neurhal_loc.errors import StoreWriteError
    from neurhal_loc.stores.pairs import read_pairs, write_pairs

    path = small_disk / "pairs.txt"
    write_pairs(path, [("q0.png", "r0.png")])
    (small_disk / "filler").write_bytes(os.urandom(1 << 20))
    free = os.statvfs(small_disk).f_bavail * os.statvfs(small_disk).f_frsize
    many = [(f"query-{i:08d}.png", f"reference-{i:08d}.png") for i in range(free // 30 + 1000)]  # > the free space
    with pytest.raises(StoreWriteError, match="pairs.txt: cannot be written"):
        write_pairs(path, many)
    assert read_pairs(path) == [("q0.png", "r0.png")]  # the earlier file, whole
    assert not (small_disk / "pairs.txt.partial").exists()


@pytest.mark.parametrize("command, extra, message", [
    (["pairs", "overlap"], ["--total", "0"], "'--total': 0 is not in the range x>=1"),
    (["pairs", "poses"], ["--top-k", "0"], "'--top-k': 0 is not in the range x>=1"),
    (["localize"], ["--estimator", "nre", "--iterations", "0"], "'--iterations': 0 is not in the range x>=1"),
    (["localize"], ["--estimator", "nre", "--min-support-fraction", "3"], "'--min-support-fraction': 3.0 is not in the range"),
    (["localize"], ["--estimator", "lo-ransac", "--matches", "nothere.h5"], "nothere.h5: missing matches file"),
])
def test_numeric_options_and_missing_stores_fail_before_any_work(command, extra, message, small_scene_dir, pairs_file,
                                                                  tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    out = tmp_path / "out.txt"
    pairs = [] if command[0] == "pairs" else ["--pairs", str(pairs_file)]
    r = CliRunner().invoke(main, [*command, "--dataset", str(small_scene_dir), *pairs, "--output", str(out), *extra])
    assert r.exit_code == 2 and message in " ".join(r.output.split()), r.output
    assert not out.exists()


def test_resuming_match_with_another_grid_cell_or_precision_is_refused(small_scene_dir, pairs_file, tmp_path, tiny_weights):
    out = tmp_path / "maps.h5"
    base = ["match", "--dataset", str(small_scene_dir), "--pairs", str(pairs_file), "--output", str(out), "--weights",
            str(tiny_weights), "--resize", "96x72", "--precision", "fp32"]
    assert CliRunner().invoke(main, base).exit_code == 0
    for option, value, shown in (("--grid-cell", "16", "grid_cell: file 8, now 16"),
                                 ("--keypoint-layout", "grid", "keypoint_layout: file 'checkerboard', now 'grid'"),
                                 ("--precision", "bf16", "precision: file 'fp32', now 'bf16'")):
        args = [a for a in base if a not in ("--precision", "fp32")] + ([option, value] if option == "--precision" else
                                                                       ["--precision", "fp32", option, value])
        r = CliRunner().invoke(main, args)
        assert r.exit_code == 2 and shown in " ".join(r.output.split()), r.output


def test_a_store_written_before_the_keypoint_layout_existed_resumes_and_reads_as_the_whole_grid(
        small_scene_dir, tmp_path, tiny_weights):
    """A maps.h5 of an earlier version has no keypoint_layout: its keypoints are every grid point. Resuming it at
    the checkerboard default is refused; with --keypoint-layout grid it resumes, and a shard written so reads
    beside it as one store (the reader and the sharded resume compare settings as the writer does), and a resume
    without --sharded does not redo the shard's pairs."""
    import shutil

    import h5py

    from neurhal_loc.data import load_dataset
    from neurhal_loc.errors import UsageError
    from neurhal_loc.matching import MatchOptions, match_pairs
    from neurhal_loc.naming import shards_dir
    from neurhal_loc.stores.maps import MapsReader

    ds = load_dataset(small_scene_dir)
    pairs = [(ds.frames[i + 1].name, ds.frames[i].name) for i in range(0, 6, 2)]
    old, grid = tmp_path / "old.h5", MatchOptions(weights=tiny_weights, network_size=(96, 72), keypoint_layout="grid")
    match_pairs(ds, ds, pairs[:1], old, grid)
    with h5py.File(old, "a") as f:
        del f.attrs["keypoint_layout"]  # as an earlier version wrote it
    with pytest.raises(DatasetError, match="keypoint_layout: file 'grid', now 'checkerboard'"):
        match_pairs(ds, ds, pairs, old, MatchOptions(weights=tiny_weights, network_size=(96, 72)))
    assert match_pairs(ds, ds, pairs[:2], old, grid).done == 1
    shard = tmp_path / "shard.h5"
    match_pairs(ds, ds, pairs[2:], shard, grid)
    shards_dir(old).mkdir()
    shutil.move(shard, shards_dir(old) / "worker-1.h5")
    with MapsReader(old) as reader:
        assert len(reader) == 3
    again = match_pairs(ds, ds, pairs, old, grid)  # a run without --sharded counts the shards' pairs as done
    assert (again.done, again.skipped) == (0, 3)
    board = tmp_path / "board.h5"
    match_pairs(ds, ds, pairs[:1], board, MatchOptions(weights=tiny_weights, network_size=(96, 72)))
    shutil.move(board, shards_dir(old) / "worker-2.h5")
    with pytest.raises(DatasetError, match=r"worker-2.h5: .*\(keypoint_layout: this file 'checkerboard', that one 'grid'\)"):
        MapsReader(old)
    with pytest.raises(UsageError, match="keypoint layout must be one of checkerboard, grid, got 'board'"):
        match_pairs(ds, ds, pairs, tmp_path / "new.h5", MatchOptions(weights=tiny_weights, keypoint_layout="board"))


def test_folder_outputs_that_are_files_and_a_second_training_run_are_refused(small_scene_dir, pairs_file, tmp_path):
    from neurhal_loc.stores.lock import OutputLock

    a_file = tmp_path / "report"
    a_file.write_text("not a folder")
    r = CliRunner().invoke(main, ["evaluate", "--dataset", str(small_scene_dir), "--pairs", str(pairs_file), "--results",
                                  f"a={tmp_path / 'none.txt'}", "--output-dir", str(a_file)])
    assert r.exit_code == 2 and "is a file; this option names a folder" in " ".join(r.output.split()), r.output
    run = tmp_path / "run"
    run.mkdir()
    holder = OutputLock(run / "train")  # as a training run in progress holds it
    try:
        config = Path(__file__).resolve().parents[1] / "configs" / "smoke.toml"
        r = CliRunner().invoke(main, ["train", "--config", str(config), "--output", str(run)])
        assert r.exit_code == 2 and "another process" in r.output, r.output
    finally:
        holder.release()


def test_extending_a_finished_match_store_on_a_full_disk_is_one_line(small_disk, small_scene_dir, pairs_file, tmp_path):
    from neurhal_loc.stores.pairs import read_pairs

    out = small_disk / "sift.h5"
    first = tmp_path / "first.txt"
    first.write_text("".join(f"{q} {r}\n" for q, r in read_pairs(pairs_file)[:2]))
    base = ["match", "--dataset", str(small_scene_dir), "--output", str(out), "--method", "sift"]
    assert CliRunner().invoke(main, [*base, "--pairs", str(first)]).exit_code == 0
    published = out.read_bytes(), (small_disk / "sift-features.h5").read_bytes()
    free = os.statvfs(small_disk).f_bavail * os.statvfs(small_disk).f_frsize
    (small_disk / "filler").write_bytes(b"\0" * (free - 4096))
    r = CliRunner().invoke(main, [*base, "--pairs", str(pairs_file)])
    assert r.exit_code == 2 and "free space and rerun" in " ".join(r.output.split()), r.output
    assert (out.read_bytes(), (small_disk / "sift-features.h5").read_bytes()) == published
    (small_disk / "filler").unlink()
    r = CliRunner().invoke(main, [*base, "--pairs", str(pairs_file)])
    assert r.exit_code == 0 and "2 already" in r.output, r.output


def test_sigterm_ends_a_process_that_loaded_pycolmap_quietly():
    # pycolmap's import puts glog's failure handler on SIGTERM: a scheduler ending a batch got a stack dump
    code = "import os, signal, time; import neurhal_loc.pose.ransac; os.kill(os.getpid(), signal.SIGTERM); time.sleep(5)"
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert done.returncode == -signal.SIGTERM and "stack trace" not in done.stderr and "Aborted" not in done.stderr, done.stderr


def test_the_settings_each_estimator_reads_and_reports_are_options_of_localize():
    """A misspelt name in an estimator's reads or reported would leave that option recorded (and a resume refused over
    it), or a threshold unnamed in reports, without any error."""
    from dataclasses import fields

    from neurhal_loc.estimators import SHIPPED_ESTIMATORS, estimator_class

    names = {f.name for f in fields(LocalizeOptions)}
    for estimator in SHIPPED_ESTIMATORS:
        cls = estimator_class(estimator)
        assert cls.reads is not None and cls.reads <= names and set(cls.reported) <= cls.reads, estimator


def test_a_results_file_records_the_settings_its_estimator_reads_and_no_other(tmp_path):
    from neurhal_loc.localization import results_settings

    identity = results_settings(LocalizeOptions("identity"), None)
    assert "ransac_min_inliers" not in identity and "min_support" not in identity and identity["seed"] == 0
    ransac = results_settings(LocalizeOptions("lo-ransac", maps=tmp_path / "maps.h5"), "w")
    assert "ransac_min_inliers" in ransac and "argmax_agreement" not in ransac and "auto_min_inliers" not in ransac
    nre = results_settings(LocalizeOptions("nre", maps=tmp_path / "maps.h5"), "w")
    assert nre["argmax_agreement"] is True and "ransac_min_inlier_ratio" in nre and "auto_min_inliers" not in nre


@pytest.mark.parametrize("text, problem", [("not json", "is not JSON:"), ("[1, 2]", "is not a JSON object")])
def test_a_settings_file_that_is_not_a_json_object_is_refused_naming_it(text, problem, small_scene_dir, tmp_path):
    """Resuming beside a settings file that is not an object (damaged, or written by another tool) is a clear error
    naming it, and the finished results stay as they were."""
    from neurhal_loc.data import load_dataset
    from neurhal_loc.naming import settings_path
    from neurhal_loc.pairs import overlap_bin_pairs

    ds = load_dataset(small_scene_dir)
    pairs, _ = overlap_bin_pairs(ds.frames, ds.frames, total=3, bins=(0.15, 0.3, 0.45, 0.6), seed=0)
    maps = write_oracle_store(ds, pairs, tmp_path / "maps.h5")
    out = tmp_path / "results.txt"
    localize(ds, ds, pairs[:2], out, LocalizeOptions("lo-ransac", maps=maps))
    before = out.read_text()
    settings_path(out).write_text(text)
    with pytest.raises(DatasetError, match=problem) as err:
        localize(ds, ds, pairs, out, LocalizeOptions("lo-ransac", maps=maps))
    assert str(settings_path(out)) in str(err.value) and out.read_text() == before
