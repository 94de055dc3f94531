"""Issue 32: malformed or foreign inputs of `import` (and HDF5 inputs of `evaluate` and `match`) are one line
naming the file, the pair or image and the problem, before anything is written; a features file is never
replaced or extended by a run with other settings than the ones that wrote it."""

import os
from pathlib import Path

import h5py
import numpy as np
import pytest
from click.testing import CliRunner, Result

from neurhal_loc.cli import main
from neurhal_loc.data import load_dataset
from neurhal_loc.stores.matches import read_matches

# Known correspondences at the 160x120 scene's own pixels (query, reference), as tests/test_importers.py has them.
TRUE_Q = np.array([[10.0, 20.0], [80.0, 60.0], [150.0, 110.0]])
TRUE_R = np.array([[12.0, 25.0], [70.0, 55.0], [140.0, 100.0]])


@pytest.fixture
def scene(small_scene_dir, tmp_path):
    ds = load_dataset(small_scene_dir)
    q, r, other = ds.names[0], ds.names[1], ds.names[2]
    pairs = tmp_path / "pairs.txt"
    pairs.write_text(f"{q} {r}\n{q} {other}\n")
    return small_scene_dir, q, r, other, pairs


def invoke(args: list) -> Result:
    return CliRunner().invoke(main, [str(a) for a in args])


def refused(args: list, *needles: str) -> str:
    """The command exits 2 with one line, 'error: ...', holding every needle; no traceback, no progress bar."""
    res = invoke(args)
    lines = [line for line in res.output.splitlines() if line.strip()]
    assert res.exit_code == 2 and len(lines) == 1 and lines[0].startswith("error:"), res.output
    for needle in needles:
        assert str(needle) in lines[0], (needle, lines[0])
    return lines[0]


def inputs(scene) -> list:
    root, _, _, _, pairs = scene
    return ["--dataset", root, "--pairs", pairs]


# --- hloc files -------------------------------------------------------------------------------------------------


def write_hloc(tmp_path, scene, matches0=None, scores0=None, keypoints_q=None):
    """hloc's features.h5 + matches.h5 for the pair (q, r), reference first under the old '_' key; None: valid."""
    _, q, r, other, _ = scene
    feats, matches = tmp_path / "feats-superpoint.h5", tmp_path / "matches-superglue.h5"
    with h5py.File(feats, "w") as f:
        for name, kps in [(q, TRUE_Q if keypoints_q is None else keypoints_q), (r, TRUE_R), (other, TRUE_R)]:
            g = f.create_group(name)
            g.create_dataset("keypoints", data=np.asarray(kps, np.float32) if np.ndim(kps) else kps)
            g.create_dataset("descriptors", data=np.zeros((256, 3), np.float16))
            g.create_dataset("image_size", data=np.array([160, 120]))
    with h5py.File(matches, "w") as f:
        g = f.create_group(f"{r.replace('/', '-')}_{q.replace('/', '-')}")  # matches0 indexes q's keypoints
        g.create_dataset("matches0", data=np.array([0, 1, 2], np.int16) if matches0 is None else matches0)
        g.create_dataset("matching_scores0", data=np.array([0.5, 0.6, 0.7], np.float16) if scores0 is None else scores0)
    return feats, matches


def import_hloc_args(scene, feats, matches, output, features=None) -> list:
    extra = ["--features", features] if features else []
    return ["import", "hloc", "--hloc-features", feats, "--hloc-matches", matches, *inputs(scene), "--output", output, *extra]


def published(tmp_path):
    """A finished import of good matches into m.h5, and its files' bytes: a failed import must leave them so."""
    return (tmp_path / "m.h5").read_bytes(), (tmp_path / "m-features.h5").read_bytes()


@pytest.fixture
def good_import(scene, tmp_path):
    good = tmp_path / "good"
    good.mkdir()
    feats, matches = write_hloc(good, scene)
    assert invoke(import_hloc_args(scene, feats, matches, tmp_path / "m.h5")).exit_code == 0
    return published(tmp_path)


def assert_untouched(tmp_path, before) -> None:
    assert published(tmp_path) == before
    assert not (tmp_path / "m.h5.partial").exists() and not (tmp_path / "m-features.h5.partial").exists()


def test_hloc_float_matches0_is_refused_not_truncated(scene, tmp_path, good_import):
    """Case 6: -0.3 cast to int was keypoint 0; every float index array is refused, integral values too."""
    _, q, r, _, _ = scene
    for values in ([0.0, -0.3, 2.0], [0.0, 1.0, 2.0]):
        feats, matches = write_hloc(tmp_path, scene, matches0=np.array(values, np.float32))
        refused(import_hloc_args(scene, feats, matches, tmp_path / "m.h5"), matches, f"pair {q} {r}",
                "matches0 holds floats, expected integer keypoint indices")
        assert_untouched(tmp_path, good_import)


HLOC_MALFORMED = {
    "matches0 shorter than the keypoints": (dict(matches0=np.array([0, 1], np.int32)), "matches", "has 2 entries for 3 keypoints"),
    "scores of another length": (dict(scores0=np.array([0.5, 0.6], np.float16)), "matches", "matching_scores0 has 2 entries for 3"),
    "index past the keypoints": (dict(matches0=np.array([0, 3, 2], np.int32)), "matches", "1 indices outside -1..2 (e.g. 3)"),
    "index below -1": (dict(matches0=np.array([0, -2, 2], np.int32)), "matches", "1 indices outside -1..2 (e.g. -2)"),
    "string indices": (dict(matches0=np.array([b"0", b"1", b"2"])), "matches", "matches0 holds strings"),
    "0-d matches0": (dict(matches0=np.int32(1)), "matches", "matches0 is a single value (0-d)"),
    "keypoints with 3 columns": (dict(keypoints_q=np.ones((3, 3))), "features", "keypoints is shape (3, 3), expected (N, 2)"),
    "0-d keypoints": (dict(keypoints_q=np.float32(1)), "features", "keypoints is a single value (0-d)"),
    "NaN keypoint": (dict(keypoints_q=[[10, 20], [np.nan, 60], [150, 110]]), "features", "1 NaN or infinite points (e.g. row 1)"),
    "inf keypoint": (dict(keypoints_q=[[10, 20], [80, 60], [np.inf, 110]]), "features", "1 NaN or infinite points (e.g. row 2)"),
}


@pytest.mark.parametrize("case", list(HLOC_MALFORMED))
def test_malformed_hloc_arrays_are_one_line_before_anything_is_written(scene, tmp_path, good_import, case):
    """Case 14 (hloc): the file, the pair (matches) or image (keypoints) and the problem."""
    _, q, r, _, _ = scene
    arrays, which, problem = HLOC_MALFORMED[case]
    feats, matches = write_hloc(tmp_path, scene, **arrays)
    where = f"image {q}" if which == "features" else f"pair {q} {r}"
    refused(import_hloc_args(scene, feats, matches, tmp_path / "m.h5"), feats if which == "features" else matches,
            where, problem)
    assert_untouched(tmp_path, good_import)


# --- SuperGlue match_pairs.py files ------------------------------------------------------------------------------


def to_resized(pts, size=(160, 120), resized=(640, 480)):
    s = np.array(resized) / np.array(size)
    return (pts + 0.5) * s - 0.5


def write_superglue(folder, **override):
    folder.mkdir(exist_ok=True)
    arrays = dict(keypoints0=to_resized(TRUE_Q).astype(np.float32), keypoints1=to_resized(TRUE_R).astype(np.float32),
                  matches=np.array([0, 1, 2]), match_confidence=np.array([0.9, 0.8, 0.7], np.float32))
    arrays.update(override)
    path = folder / "frame-000000.color_frame-000001.color_matches.npz"
    np.savez(path, **arrays)
    return path


SUPERGLUE_MALFORMED = {
    "matches longer than keypoints0": (dict(matches=np.array([0, 1, 2, -1])), "matches has 4 entries for 3 keypoints"),
    "confidence of another length": (dict(match_confidence=np.ones(2, np.float32)), "match_confidence has 2 entries for 3"),
    "index past keypoints1": (dict(matches=np.array([0, 1, 5])), "1 indices outside -1..2 (e.g. 5)"),
    "float indices": (dict(matches=np.array([0.0, 0.7, 2.0])), "matches holds floats"),
    "string indices": (dict(matches=np.array(["0", "1", "2"])), "matches holds strings"),
    "keypoints with 3 columns": (dict(keypoints0=np.ones((3, 3), np.float32)), "keypoints0 is shape (3, 3)"),
    "0-d matches": (dict(matches=np.array(1)), "matches is a single value (0-d)"),
    "NaN keypoint": (dict(keypoints1=np.array([[1, 2], [np.nan, 3], [4, 5]], np.float32)), "keypoints1 holds 1 NaN"),
}


@pytest.mark.parametrize("case", list(SUPERGLUE_MALFORMED))
def test_malformed_superglue_arrays_are_one_line_before_anything_is_written(scene, tmp_path, good_import, case):
    """Case 14 (superglue)."""
    _, q, r, _, _ = scene
    override, problem = SUPERGLUE_MALFORMED[case]
    path = write_superglue(tmp_path / "dump", **override)
    refused(["import", "superglue", tmp_path / "dump", *inputs(scene), "--output", tmp_path / "m.h5"], path,
            f"pair {q} {r}", problem)
    assert_untouched(tmp_path, good_import)


def test_an_empty_superglue_file_or_a_missing_folder_is_one_line(scene, tmp_path, good_import):
    path = write_superglue(tmp_path / "dump")
    path.write_bytes(b"")  # a match_pairs.py run killed while writing it
    refused(["import", "superglue", tmp_path / "dump", *inputs(scene), "--output", tmp_path / "m.h5"], path,
            "is not a SuperGlue matches file")
    refused(["import", "superglue", tmp_path / "none", *inputs(scene), "--output", tmp_path / "m.h5"], tmp_path / "none",
            "missing folder")
    refused(["import", "superglue", path, *inputs(scene), "--output", tmp_path / "m.h5"], path, "is a file: give the folder")
    assert_untouched(tmp_path, good_import)


# --- LoFTR dumps -------------------------------------------------------------------------------------------------


def write_loftr(path, scene, **override):
    _, q, r, _, _ = scene
    entry = {"pair_names": (q, r), "mkpts0_f": TRUE_Q.astype(np.float32), "mkpts1_f": TRUE_R.astype(np.float32),
             "mconf": np.array([0.9, 0.8, 0.7], np.float32)}
    entry.update(override)
    np.save(path, np.array([entry], dtype=object), allow_pickle=True)
    return path


LOFTR_MALFORMED = {
    "point lists of two lengths": (dict(mkpts1_f=TRUE_R[:2].astype(np.float32)), "mkpts1_f has 2 points, the other image's 3"),
    "confidence of another length": (dict(mconf=np.ones(4, np.float32)), "mconf has 4 entries for 3 matches"),
    "points with 3 columns": (dict(mkpts0_f=np.ones((3, 3), np.float32)), "mkpts0_f is shape (3, 3)"),
    "0-d points": (dict(mkpts0_f=np.float32(3)), "mkpts0_f is a single value (0-d)"),
    "string points": (dict(mkpts0_f=np.array([["a", "b"]] * 3)), "mkpts0_f holds strings"),
    "inf point": (dict(mkpts0_f=np.array([[1, 2], [3, 4], [np.inf, 5]], np.float32)), "mkpts0_f holds 1 NaN or infinite"),
}


@pytest.mark.parametrize("case", list(LOFTR_MALFORMED))
def test_malformed_loftr_arrays_are_one_line_before_anything_is_written(scene, tmp_path, good_import, case):
    """Case 14 (loftr)."""
    _, q, r, _, _ = scene
    override, problem = LOFTR_MALFORMED[case]
    path = write_loftr(tmp_path / "LoFTR_pred_eval.npy", scene, **override)
    refused(["import", "loftr", path, *inputs(scene), "--output", tmp_path / "m.h5"], path, f"entry 0, pair {q} {r}",
            problem)
    assert_untouched(tmp_path, good_import)


# --- a text file where HDF5 is read; unreadable inputs ------------------------------------------------------------


def test_a_text_file_given_to_import_hloc_is_not_an_hdf5_file(scene, tmp_path, good_import):
    """Case 15: hloc's features or matches given as a text file."""
    feats, matches = write_hloc(tmp_path, scene)
    notes = tmp_path / "notes.txt"
    notes.write_text("pairs to look at again\n")
    for args in ((notes, matches), (feats, notes)):
        refused(import_hloc_args(scene, *args, tmp_path / "m.h5"), notes, "is not an HDF5 file")
        assert_untouched(tmp_path, good_import)
    # and notes named as the import's --output are never replaced by it
    refused(import_hloc_args(scene, feats, matches, notes), notes, "is not an HDF5 file", "never replaces it")
    assert notes.read_text() == "pairs to look at again\n"


def test_evaluate_matches_that_are_a_text_file_is_one_line(scene, tmp_path):
    root, _, _, _, pairs = scene
    notes = tmp_path / "notes.txt"
    notes.write_text("sift looked fine\n")
    (tmp_path / "results.txt").write_text("")
    refused(["evaluate", "--dataset", root, "--pairs", pairs, "--results", f"X={tmp_path / 'results.txt'}",
             "--matches", f"sift={notes}", "--output-dir", tmp_path / "report"], notes, "is not an HDF5 file")
    assert not (tmp_path / "report").exists()  # refused before the report folder is made


@pytest.mark.parametrize("which", ["--output", "--features"])
def test_match_never_extends_or_replaces_an_output_that_is_not_hdf5(scene, tmp_path, which):
    notes = tmp_path / "notes.txt"
    notes.write_text("my notes, not a store\n")
    args = ["match", *inputs(scene), "--method", "sift", "--output", notes if which == "--output" else tmp_path / "s.h5"]
    if which == "--features":
        args += ["--features", notes]
    refused(args, notes, "is not an HDF5 file", f"never replaces it: use another {which}")
    assert notes.read_text() == "my notes, not a store\n"
    assert [p.name for p in tmp_path.glob("notes.txt*")] == ["notes.txt"]  # no .partial, no lock left


def unreadable_inputs(scene, tmp_path) -> dict:
    """Each import's input file, with its command."""
    feats, matches = write_hloc(tmp_path, scene)
    npz = write_superglue(tmp_path / "dump")
    npy = write_loftr(tmp_path / "LoFTR_pred_eval.npy", scene)
    out = ["--output", tmp_path / "m.h5"]
    return {"hloc": (feats, import_hloc_args(scene, feats, matches, tmp_path / "m.h5")),
            "superglue": (npz, ["import", "superglue", tmp_path / "dump", *inputs(scene), *out]),
            "loftr": (npy, ["import", "loftr", npy, *inputs(scene), *out])}


def import_directly(importer: str, scene, tmp_path) -> None:
    """The importer itself, as a Python caller (or the CLI past click's own checks) runs it."""
    from neurhal_loc import importers

    root, q, r, other, _ = scene
    ds = load_dataset(root)
    pairs, out = [(q, r), (q, other)], dict(output=tmp_path / "m.h5", features=tmp_path / "m-features.h5")
    if importer == "hloc":
        importers.import_hloc(tmp_path / "feats-superpoint.h5", tmp_path / "matches-superglue.h5", pairs, ds, ds, **out)
    else:
        importers.import_loftr(tmp_path / "LoFTR_pred_eval.npy", pairs, ds, ds, **out)


@pytest.mark.parametrize("importer", ["hloc", "superglue", "loftr"])
def test_an_unreadable_input_file_is_one_line_naming_it(scene, tmp_path, importer):
    """Run without root's power to read any file (setpriv as root): the command, and the importer as a Python
    caller runs it, each in its own process."""
    import subprocess
    import sys

    from .privileges import as_a_user

    user = as_a_user()
    path, args = unreadable_inputs(scene, tmp_path)[importer]
    root, q, r, other, _ = scene
    direct = ("import sys; from pathlib import Path; sys.path.insert(0, sys.argv[1]);"
              "from tests.test_import_validation import import_directly; from neurhal_loc.errors import DatasetError\n"
              "try:\n    import_directly(sys.argv[2], (Path(sys.argv[3]), *sys.argv[4:7], None), Path(sys.argv[7]))\n"
              "except DatasetError as err:\n    print(f'{err.path}|{err}')")
    path.chmod(0)
    try:
        done = subprocess.run([*user, str(Path(sys.executable).parent / "neurhal-loc"), *map(str, args)],
                              capture_output=True, text=True, timeout=300, env={**os.environ, "COLUMNS": "1000"})
        text = done.stdout + done.stderr
        if importer == "superglue":  # a file inside NPZ_DIR: only the importer reads it
            assert done.returncode == 2 and f"{path}: cannot be read (Permission denied)" in text, text
        else:  # named on the command line: click's own check refuses it first, naming it
            assert done.returncode == 2 and f"{path}' is not readable" in text, text
            done = subprocess.run([*user, sys.executable, "-c", direct, str(Path(__file__).resolve().parents[1]), importer,
                                   str(root), q, r, other, str(tmp_path)], capture_output=True, text=True, timeout=300)
            assert done.stdout.startswith(f"{path}|") and "cannot be read (Permission denied)" in done.stdout, \
                done.stdout + done.stderr
    finally:
        path.chmod(0o644)
    assert not (tmp_path / "m.h5").exists()


# --- one features file named by two stores ------------------------------------------------------------------------


def test_an_import_never_replaces_features_another_imports_matches_index(scene, tmp_path):
    """Case 5: two imports naming one --features; the second would break the first's matches."""
    _, q, r, _, _ = scene
    shared = tmp_path / "shared-features.h5"
    path = write_superglue(tmp_path / "dump")
    superglue = ["import", "superglue", path.parent, *inputs(scene), "--output", tmp_path / "a.h5", "--features", shared]
    assert invoke(superglue).exit_code == 0
    before = shared.read_bytes(), (tmp_path / "a.h5").read_bytes()
    feats, matches = write_hloc(tmp_path, scene)
    refused(import_hloc_args(scene, feats, matches, tmp_path / "b.h5", shared), shared,
            f"import superglue for the matches in {(tmp_path / 'a.h5').resolve()}",
            f"import hloc for the matches in {(tmp_path / 'b.h5').resolve()}")
    assert (shared.read_bytes(), (tmp_path / "a.h5").read_bytes()) == before
    assert not (tmp_path / "b.h5").exists()
    assert invoke(superglue).exit_code == 0  # the same store rebuilt: its own features are replaced
    kq, kr, _ = read_matches(tmp_path / "a.h5", shared, q, r)
    np.testing.assert_allclose(kq, TRUE_Q, atol=1e-4)


def test_an_import_never_replaces_a_matchers_features(scene, tmp_path):
    sift = ["match", *inputs(scene), "--method", "sift", "--output", tmp_path / "s.h5"]
    assert invoke(sift).exit_code == 0
    before = (tmp_path / "s-features.h5").read_bytes()
    feats, matches = write_hloc(tmp_path, scene)
    refused(import_hloc_args(scene, feats, matches, tmp_path / "b.h5", tmp_path / "s-features.h5"),
            tmp_path / "s-features.h5", "written by matcher sift, max_keypoints 2048, resize native", "import hloc")
    assert (tmp_path / "s-features.h5").read_bytes() == before
    # hloc's own features file (descriptors, no settings of ours) named as --features: the user's input is kept too
    refused(import_hloc_args(scene, feats, matches, tmp_path / "b.h5", feats), feats, "a matcher or another tool")


def test_match_never_extends_an_imports_features(scene, tmp_path):
    """Case 5: sift would have reused the import's 3 keypoints of an image and stored matches over its own."""
    feats, matches = write_hloc(tmp_path, scene)
    assert invoke(import_hloc_args(scene, feats, matches, tmp_path / "m.h5")).exit_code == 0
    imported = tmp_path / "m-features.h5"
    before = imported.read_bytes()
    sift = ["match", *inputs(scene), "--method", "sift", "--output", tmp_path / "s.h5", "--features", imported]
    refused(sift, imported, f"was made with import hloc for the matches in {(tmp_path / 'm.h5').resolve()}",
            "this run has matcher sift, max_keypoints 2048, resize native")
    assert imported.read_bytes() == before and not (tmp_path / "s.h5").exists()
    assert not list(tmp_path.glob("*.partial"))  # refused before any .partial copy was made
    with h5py.File(imported, "a") as f:  # as an import of an earlier version left it: no settings recorded
        for key in list(f.attrs):
            del f.attrs[key]
    refused(sift, imported, "an import of an earlier neurhal-loc")


def test_features_of_the_same_matcher_settings_are_reused_others_refused(scene, tmp_path):
    _, q, r, _, _ = scene
    shared = tmp_path / "sift-features.h5"

    def sift(output, *extra):
        return ["match", *inputs(scene), "--method", "sift", "--output", output, "--features", shared, *extra]

    assert invoke(sift(tmp_path / "a.h5")).exit_code == 0
    assert invoke(sift(tmp_path / "b.h5")).exit_code == 0  # same settings: the features are reused
    for output in ("a.h5", "b.h5"):
        kq, kr, _ = read_matches(tmp_path / output, shared, q, r)
        assert len(kq) > 0
    before = shared.read_bytes()
    refused(sift(tmp_path / "c.h5", "--max-keypoints", "300"), shared, "max_keypoints 2048, this run has 300")
    assert shared.read_bytes() == before and not list(tmp_path.glob("*.partial"))


def test_an_import_rerun_after_its_folder_moved_or_from_an_earlier_version_replaces_its_own_features(scene, tmp_path):
    import shutil

    import h5py

    first = tmp_path / "first"
    first.mkdir()
    feats, matches = write_hloc(first, scene)
    assert invoke(import_hloc_args(scene, feats, matches, first / "m.h5")).exit_code == 0
    moved = tmp_path / "moved"
    shutil.move(first, moved)  # the recorded owner (first/m.h5) is gone: nothing else can index these features
    feats, matches = moved / feats.name, moved / matches.name
    assert invoke(import_hloc_args(scene, feats, matches, moved / "m.h5")).exit_code == 0
    with h5py.File(moved / "m-features.h5", "a") as f:  # as an import of an earlier version left it: no owner
        for key in list(f.attrs):
            del f.attrs[key]
    assert invoke(import_hloc_args(scene, feats, matches, moved / "m.h5")).exit_code == 0  # its own default file
