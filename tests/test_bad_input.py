"""Each named bad input gives a DatasetError that names the file and the problem."""

import shutil

import numpy as np
import pytest
from click.testing import CliRunner

from neurhal_loc.cli import main
from neurhal_loc.data import load_dataset, load_queries
from neurhal_loc.errors import DatasetError

from .privileges import as_a_user


@pytest.fixture
def scene_copy(small_scene_dir, tmp_path):
    dst = tmp_path / "room"
    shutil.copytree(small_scene_dir, dst)
    return dst


def only_problem(ds, path_name):
    matches = [p for p in ds.problems if p.path is not None and p.path.name == path_name]
    assert len(matches) == 1, [str(p) for p in ds.problems]
    return matches[0]


def test_missing_depth_file(scene_copy):
    (scene_copy / "frame-000003.depth.png").unlink()
    ds = load_dataset(scene_copy)
    assert "missing depth file" in only_problem(ds, "frame-000003.depth.png").problem
    assert "frame-000003.color.png" not in ds


def test_unreadable_image(scene_copy):
    (scene_copy / "frame-000004.color.png").write_bytes(b"not a png at all")
    ds = load_dataset(scene_copy)
    assert "unreadable image" in only_problem(ds, "frame-000004.color.png").problem


def test_truncated_image_is_found_when_decoded(scene_copy):
    path = scene_copy / "frame-000005.color.png"
    path.write_bytes(path.read_bytes()[:200])  # header intact, pixels cut
    ds = load_dataset(scene_copy)
    with pytest.raises(DatasetError, match="frame-000005.color.png: unreadable image"):
        ds["frame-000005.color.png"].load_color()


def test_depth_size_not_matching_colour(scene_copy):
    import cv2

    cv2.imwrite(str(scene_copy / "frame-000006.depth.png"), np.full((50, 160), 1000, np.uint16))
    ds = load_dataset(scene_copy)
    assert "does not match colour size 160x120" in only_problem(ds, "frame-000006.depth.png").problem


def test_depth_of_wrong_type(scene_copy):
    import cv2

    cv2.imwrite(str(scene_copy / "frame-000007.depth.png"), np.full((120, 160, 3), 100, np.uint8))
    ds = load_dataset(scene_copy)
    with pytest.raises(DatasetError, match="frame-000007.depth.png: depth image has 3 channels"):
        ds["frame-000007.color.png"].load_depth()


def test_non_rigid_pose(scene_copy):
    np.savetxt(scene_copy / "frame-000008.pose.txt", np.diag([2.0, 1.0, 1.0, 1.0]))
    np.savetxt(scene_copy / "frame-000009.pose.txt", np.full((4, 4), np.nan))
    (scene_copy / "frame-000010.pose.txt").write_text("1 0 0\n0 1 0\n")
    ds = load_dataset(scene_copy)
    assert "not orthonormal" in only_problem(ds, "frame-000008.pose.txt").problem
    assert "inf or NaN" in only_problem(ds, "frame-000009.pose.txt").problem
    assert "expected 4x4" in only_problem(ds, "frame-000010.pose.txt").problem


def test_missing_or_zero_intrinsics(scene_copy):
    (scene_copy / "camera-intrinsics.txt").unlink()
    # the 7-Scenes default cameras are for its 640x480 frames only
    with pytest.raises(DatasetError, match="camera-intrinsics.txt: missing intrinsics; frames of 160x120 are not 7-Scenes' 640x480"):
        load_dataset(scene_copy)
    np.savetxt(scene_copy / "camera-intrinsics.txt", np.array([[0, 0, 80], [0, 0, 60], [0, 0, 1.0]]))
    with pytest.raises(DatasetError, match="non-positive focal length"):
        load_dataset(scene_copy)
    # an explicit override rescues a dataset without intrinsics
    assert len(load_dataset(scene_copy, intrinsics=(140, 140, 79.5, 59.5))) > 0


def test_not_a_dataset(tmp_path):
    with pytest.raises(DatasetError, match="no known dataset layout"):
        load_dataset(tmp_path)
    with pytest.raises(DatasetError, match="does not exist"):
        load_dataset(tmp_path / "nowhere")


def test_dvmvs_pose_count_mismatch(tmp_path, small_scene_dir):
    root = tmp_path / "dvmvs"
    (root / "images").mkdir(parents=True)
    (root / "depth").mkdir()
    shutil.copy(small_scene_dir / "frame-000000.color.png", root / "images" / "00000.png")
    shutil.copy(small_scene_dir / "frame-000000.depth.png", root / "depth" / "00000.png")
    np.savetxt(root / "K.txt", np.array([[140, 0, 79.5], [0, 140, 59.5], [0, 0, 1.0]]))
    (root / "poses.txt").write_text(" ".join(["1 0 0 0 0 1 0 0 0 0 1 0 0 0 0 1"] * 1) + "\n" + "1 0 0 0 0 1 0 0 0 0 1 0 0 0 0 1\n")
    with pytest.raises(DatasetError, match="poses.txt: has 2 poses for 1 images"):
        load_dataset(root)


def test_query_list_errors(small_scene_dir, tmp_path):
    lst = tmp_path / "q.txt"
    lst.write_text("frame-000000.color.png OPENCV 160 120 140 140 80 60 0.1 0 0 0\n")
    with pytest.raises(DatasetError, match="q.txt: line 1 .*non-zero distortion"):
        load_queries(small_scene_dir, lst)
    lst.write_text("frame-000000.color.png PINHOLE 320 240 140 140 80 60\n")
    with pytest.raises(DatasetError, match="image is 160x120 but q.txt gives 320x240"):
        load_queries(small_scene_dir, lst)
    lst.write_text("missing.png PINHOLE 160 120 140 140 80 60\n")
    with pytest.raises(DatasetError, match="missing.png: missing image file"):
        load_queries(small_scene_dir, lst)


def test_dataset_info_reports_every_problem(scene_copy):
    (scene_copy / "frame-000003.depth.png").unlink()
    (scene_copy / "frame-000004.color.png").write_bytes(b"garbage")
    np.savetxt(scene_copy / "frame-000008.pose.txt", np.diag([2.0, 1.0, 1.0, 1.0]))
    path = scene_copy / "frame-000011.color.png"
    path.write_bytes(path.read_bytes()[:200])
    result = CliRunner().invoke(main, ["dataset", "info", str(scene_copy)])
    assert result.exit_code == 0, result.output
    out = " ".join(result.output.split())
    for fragment in ("missing depth file", "unreadable image", "not orthonormal", "frame-000003.depth.png",
                     "frame-000004.color.png", "frame-000008.pose.txt", "frame-000011.color.png"):
        assert fragment in out, fragment
    assert "4 file(s) have problems" in out


def test_cli_error_is_one_clear_line(tmp_path):
    result = CliRunner().invoke(main, ["dataset", "info", str(tmp_path / "nowhere")])
    assert result.exit_code == 2
    assert "error:" in result.output and "does not exist" in result.output
    assert "Traceback" not in result.output


# ---------------------------------------------------------------------------------------------
# Output files that are damaged, foreign, or cannot be written


def _identity_run(ds, out, n):
    from neurhal_loc.localization import LocalizeOptions, localize

    pairs = [(ds.names[i], ds.names[i + 1]) for i in range(n)]
    return pairs, localize(ds, ds, pairs, out, LocalizeOptions("identity"))


def test_results_records_with_malformed_lines_are_redone_not_fatal(small_scene_dir, tmp_path, caplog):
    from neurhal_loc.naming import records_path
    from neurhal_loc.stores.results import read_results

    ds = load_dataset(small_scene_dir)
    out = tmp_path / "results.txt"
    pairs, _ = _identity_run(ds, out, 4)
    lines = records_path(out).read_text().splitlines()
    lines[1] = "{not json"  # a damaged record in the middle
    records_path(out).write_text("\n".join(lines) + "\n")
    _, summary = _identity_run(ds, out, 4)
    assert summary.skipped == 3 and summary.localized == 1  # only the damaged query is redone
    assert "results.txt.jsonl: lines 2 are not JSON records" in caplog.text
    assert len(read_results(out)) == 4 and len(records_path(out).read_text().splitlines()) == 4


def test_results_file_of_another_tool_is_not_overwritten(small_scene_dir, tmp_path):
    ds = load_dataset(small_scene_dir)
    out = tmp_path / "hloc_results.txt"
    theirs = f"{ds.names[0]} 1 0 0 0 0 0 0\n"
    out.write_text(theirs)
    with pytest.raises(DatasetError, match="hloc_results.txt: holds poses but no hloc_results.txt.jsonl"):
        _identity_run(ds, out, 2)
    assert out.read_text() == theirs


def test_disk_full_while_writing_results_keeps_what_was_recorded(small_scene_dir, tmp_path, monkeypatch):
    from neurhal_loc.errors import StoreWriteError
    from neurhal_loc.stores.results import ResultsWriter, read_results

    ds = load_dataset(small_scene_dir)
    out = tmp_path / "results.txt"
    real = ResultsWriter._write_line
    calls = {"n": 0}

    def write_until_full(path, line):
        calls["n"] += 1
        if calls["n"] == 5:  # the third query's pose line
            raise OSError(28, "No space left on device")
        return real(path, line)

    monkeypatch.setattr(ResultsWriter, "_write_line", staticmethod(write_until_full))
    with pytest.raises(StoreWriteError, match="No space left on device.*2 queries recorded before are safe"):
        _identity_run(ds, out, 4)
    monkeypatch.setattr(ResultsWriter, "_write_line", staticmethod(real))
    assert len(read_results(out)) == 2
    _, summary = _identity_run(ds, out, 4)  # space is back: resume
    assert summary.skipped == 2 and summary.localized == 2 and len(read_results(out)) == 4


def test_disk_full_while_writing_matches_leaves_the_finished_store_alone(small_scene_dir, tmp_path, monkeypatch):
    from neurhal_loc.errors import StoreWriteError
    from neurhal_loc.matching import match_pairs_local
    from neurhal_loc.matchers import MatcherSpec
    from neurhal_loc.stores.matches import FeatureMatchWriter, read_matches

    ds = load_dataset(small_scene_dir)
    pairs = [(ds.names[0], ds.names[1]), (ds.names[1], ds.names[2]), (ds.names[2], ds.names[3])]
    out = tmp_path / "sift.h5"
    match_pairs_local(ds, ds, pairs[:1], out, MatcherSpec("sift"))
    before = out.read_bytes()
    real = FeatureMatchWriter._write_matches
    calls = {"n": 0}

    def write_until_full(self, *args):
        calls["n"] += 1
        if calls["n"] == 2:
            raise OSError(28, "No space left on device")
        return real(self, *args)

    monkeypatch.setattr(FeatureMatchWriter, "_write_matches", write_until_full)
    with pytest.raises(StoreWriteError, match="sift.h5.partial: cannot be written.*No space left"):
        match_pairs_local(ds, ds, pairs, out, MatcherSpec("sift"))
    assert out.read_bytes() == before  # the finished store is untouched
    monkeypatch.setattr(FeatureMatchWriter, "_write_matches", real)
    summary = match_pairs_local(ds, ds, pairs, out, MatcherSpec("sift"))  # resumes from the partial file
    assert summary.skipped == 2 and summary.done == 1
    for q, r in pairs:
        read_matches(out, tmp_path / "sift-features.h5", q, r)


# ---------------------------------------------------------------------------------------------
# Batches in which nothing succeeded


@pytest.fixture
def nested_scene(small_scene_dir, tmp_path):
    """The small scene under images/: its frames are named images/frame-*.color.png, like DeepVideoMVS'."""
    root = tmp_path / "nested"
    shutil.copytree(small_scene_dir, root / "images")
    return root


def _error_lines(output: str) -> list[str]:
    return [line for line in output.splitlines() if line.startswith("error:")]


@pytest.mark.parametrize("stage, extra, noun", [
    ("match", ["--resize", "96x72"], "pairs"),
    ("localize", ["--estimator", "identity"], "queries"),
])
def test_a_batch_whose_every_pair_misses_the_folder_prefix_exits_1_naming_the_name_meant(
        stage, extra, noun, nested_scene, small_scene_dir, tiny_weights, tmp_path):
    from neurhal_loc.stores.pairs import write_pairs

    flat = load_dataset(small_scene_dir).names  # the names without the images/ prefix
    pairs_file = write_pairs(tmp_path / "pairs.txt", [(flat[0], flat[1]), (flat[2], flat[3])])
    out = tmp_path / ("maps.h5" if stage == "match" else "results.txt")
    weights = ["--weights", str(tiny_weights)] if stage == "match" else []
    r = CliRunner().invoke(main, [stage, "--dataset", str(nested_scene), "--pairs", str(pairs_file), "--output", str(out),
                                  *weights, *extra])
    assert r.exit_code == 1, r.output
    assert "Traceback" not in r.output
    errors = _error_lines(r.output)
    assert len(errors) == 1, r.output  # the summary is one line, naming the pairs file and the name meant
    assert errors[0].startswith(f"error: all 2 {noun} failed: {pairs_file} names images the dataset lacks in 2 of 2 pairs")
    assert f"query {flat[0]} is not in the dataset (did you mean images/{flat[0]}?)" in errors[0]
    assert "rerun the command to retry" not in r.output  # a rerun would fail the same way


def test_match_failed_pairs_of_bad_input_are_not_told_to_rerun(nested_scene, tiny_weights, tmp_path):
    from neurhal_loc.stores.pairs import write_pairs

    names = load_dataset(nested_scene).names
    pairs_file = write_pairs(tmp_path / "pairs.txt", [(names[0], names[1]), (names[2], "frame-000003.color.png")])
    r = CliRunner().invoke(main, ["match", "--dataset", str(nested_scene), "--pairs", str(pairs_file), "--output",
                                  str(tmp_path / "maps.h5"), "--weights", str(tiny_weights), "--resize", "96x72"])
    assert r.exit_code == 0, r.output  # one pair matched: the batch did something
    text = " ".join(r.output.split())
    assert "1 pairs matched" in text and "1 failed" in text and not _error_lines(r.output)
    assert "reference frame-000003.color.png is not in the dataset (did you mean images/frame-000003.color.png?)" in text
    assert "(bad input: fix it, then rerun)" in text and "rerun the command to retry" not in text


def test_matches_of_another_features_file_fail_their_queries_naming_both_files(small_scene_dir, tmp_path):
    import json

    names = [f.name for f in load_dataset(small_scene_dir).frames]
    pairs = tmp_path / "pairs.txt"
    pairs.write_text(f"{names[0]} {names[3]}\n{names[1]} {names[4]}\n")
    for name, budget in (("big", "2048"), ("small", "16")):
        r = CliRunner().invoke(main, ["match", "--method", "sift", "--dataset", str(small_scene_dir), "--pairs", str(pairs),
                                      "--output", str(tmp_path / f"{name}.h5"), "--max-keypoints", budget])
        assert r.exit_code == 0, r.output
    out = tmp_path / "r.txt"
    r = CliRunner().invoke(main, ["localize", "--dataset", str(small_scene_dir), "--pairs", str(pairs), "--estimator",
                                  "lo-ransac", "--matches", str(tmp_path / "big.h5"), "--features",
                                  str(tmp_path / "small-features.h5"), "--output", str(out)])
    records = [json.loads(line) for line in (tmp_path / "r.txt.jsonl").read_text().splitlines()]
    assert r.exit_code == 1 and len(records) == 2, r.output  # nothing posed
    for record in records:  # final and told: not "a rerun tries it again" for ever
        assert record["status"] == "failed" and not record.get("retry"), record
        assert "small-features.h5 does not hold" in record["reason"] and "another features file" in record["reason"]


def test_a_frame_of_another_size_than_its_datasets_one_intrinsics_is_skipped(scene_copy):
    import cv2

    before = load_dataset(scene_copy)
    odd = before.frames[3]
    w, h = odd.image_size
    for path in (odd.color_path, odd.depth_path):  # the frame at half size, its colour and depth together
        image = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
        cv2.imwrite(str(path), cv2.resize(image, (w // 2, h // 2), interpolation=cv2.INTER_NEAREST))
    ds = load_dataset(scene_copy)
    assert odd.name not in ds and len(ds) == len(before) - 1  # not matched or posed with another size's K
    problem = only_problem(ds, odd.color_path.name)
    assert problem.problem == (f"is {w // 2}x{h // 2}, but its intrinsics ({scene_copy / 'camera-intrinsics.txt'}) are "
                               f"shared with frames of {w}x{h}: skipped (its K would be wrong)")


def test_unreadable_intrinsics_poses_and_results_are_one_line_naming_them(scene_copy, tmp_path):
    import json
    import subprocess
    import sys
    from pathlib import Path

    command = [*as_a_user(), str(Path(sys.executable).parent / "neurhal-loc")]
    intrinsics, pose = scene_copy / "camera-intrinsics.txt", scene_copy / "frame-000003.pose.txt"
    intrinsics.chmod(0)
    done = subprocess.run([*command, "dataset", "info", str(scene_copy)], capture_output=True, text=True, timeout=120)
    assert done.returncode == 2 and f"{intrinsics}: cannot be read (Permission denied)" in done.stderr + done.stdout
    assert "Traceback" not in done.stderr
    intrinsics.chmod(0o644)
    pose.chmod(0)  # one frame's pose: that frame skipped with the reason, the others read
    done = subprocess.run([*command, "dataset", "info", str(scene_copy), "--json"], capture_output=True, text=True, timeout=120)
    problems = json.loads(done.stdout)["problems"]  # [reason, count, example files]
    assert done.returncode == 0 and problems == [["cannot be read (Permission denied)", 1, [str(pose)]]], problems
    pose.chmod(0o644)
    names = [f.name for f in load_dataset(scene_copy).frames]
    pairs, results = tmp_path / "pairs.txt", tmp_path / "r.txt"
    pairs.write_text(f"{names[0]} {names[1]}\n")
    results.write_text(f"{names[0]} 1 0 0 0 0 0 0\n")
    results.chmod(0)
    done = subprocess.run([*command, "evaluate", "--dataset", str(scene_copy), "--pairs", str(pairs), "--results",
                           f"x={results}", "--output-dir", str(tmp_path / "report")], capture_output=True, text=True, timeout=300)
    assert done.returncode == 2 and f"{results}: Permission denied" in done.stderr + done.stdout, done.stderr[-2000:]
    assert "Traceback" not in done.stderr


def test_errors_survive_pickling_as_a_dataset_that_holds_them_goes_to_ray_workers(scene_copy):
    import pickle

    from neurhal_loc.errors import MissingInputError, StoreWriteError

    for error in (DatasetError(scene_copy / "a.png", "unreadable"), StoreWriteError(None, "disk full"),
                  MissingInputError(scene_copy, "no maps yet")):
        copy = pickle.loads(pickle.dumps(error))
        assert type(copy) is type(error) and str(copy) == str(error) and copy.path == error.path
    (scene_copy / "frame-000002.depth.png").unlink()  # a skipped frame: a problem the dataset carries
    ds = load_dataset(scene_copy)
    assert ds.problems and [str(p) for p in pickle.loads(pickle.dumps(ds)).problems] == [str(p) for p in ds.problems]


def test_sequences_sharing_one_intrinsics_file_above_them_must_share_its_size(scene_copy):
    import cv2

    before = load_dataset(scene_copy)
    second = scene_copy / "seq-02"  # below the root's camera-intrinsics.txt, as 7-Scenes-like trees hold them
    second.mkdir()
    moved = before.frames[:3]
    for frame in moved:
        for path in (frame.color_path, frame.depth_path):
            image = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
            w, h = image.shape[1], image.shape[0]
            cv2.imwrite(str(second / path.name), cv2.resize(image, (w // 2, h // 2), interpolation=cv2.INTER_NEAREST))
            path.unlink()
        frame.color_path.with_name(frame.color_path.name.replace(".color.png", ".pose.txt")).rename(
            second / frame.color_path.name.replace(".color.png", ".pose.txt"))
    ds = load_dataset(scene_copy)
    assert len(ds) == len(before) - 3 and not any(name.startswith("seq-02/") for name in ds.names)
    assert sum("are shared with frames of" in p.problem for p in ds.problems) == 3
