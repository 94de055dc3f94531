"""Issue 32, items 3, 4, 7, 16 and 19: image names that two datasets, two pairs or one pairs line cannot share, and text
outputs that never replace a file of another kind. Real files, real commands, one line each (exit 2)."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import h5py
import numpy as np
import pytest
from click.testing import CliRunner

from neurhal_loc.cli import main
from neurhal_loc.data import load_dataset
from neurhal_loc.data.queries import load_queries, load_references_and_queries
from neurhal_loc.data.synthetic import SceneConfig, SyntheticScene
from neurhal_loc.errors import DatasetError, StoreWriteError
from neurhal_loc.geometry import invert_pose
from neurhal_loc.naming import records_path
from neurhal_loc.stores.pairs import read_pairs, write_pairs

from .layout_writers import write_tum

REPO = Path(__file__).resolve().parents[1]
NOT_UTF8 = os.fsdecode(b"frame-\xff.png")  # how Python lists a file name of bytes that are not UTF-8


def run(*args):
    return CliRunner().invoke(main, [str(a) for a in args])


def one_error(result) -> str:
    """The one 'error:' line of a refused command (exit 2, no traceback), its whitespace joined."""
    assert result.exit_code == 2, result.output
    assert "Traceback" not in result.output
    errors = [line for line in result.output.splitlines() if line.startswith("error:")]
    assert len(errors) == 1, result.output
    return " ".join(result.output.split())


def _pairs_file(path: Path, *pairs: tuple[str, str]) -> Path:
    path.write_text("".join(f"{q} {r}\n" for q, r in pairs))
    return path


# ---------------------------------------------------------------------------------------------
# Item 3: a separate query dataset whose images share names with the references'


@pytest.fixture
def two_sequences(small_scene_dir, tmp_path) -> tuple[Path, Path]:
    """Two sequences of one scene as 7-Scenes holds them, each numbered from frame-000000: seq-01 holds the
    scene's frames 0-5, seq-02 its frames 6-11, so both hold a frame-000003.color.png (another image)."""
    scene = tmp_path / "scene"
    for seq, first in (("seq-01", 0), ("seq-02", 6)):
        folder = scene / seq
        folder.mkdir(parents=True)
        shutil.copy(small_scene_dir / "camera-intrinsics.txt", folder)
        for i in range(6):
            for part in ("color.png", "depth.png", "pose.txt"):
                shutil.copy(small_scene_dir / f"frame-{first + i:06d}.{part}", folder / f"frame-{i:06d}.{part}")
    return scene / "seq-01", scene / "seq-02"


@pytest.mark.parametrize("command", ["pairs", "match", "localize", "check-poses"])
def test_two_datasets_with_one_image_name_are_refused_naming_both_files_before_any_work(command, two_sequences, tmp_path):
    references, queries = two_sequences
    pairs = _pairs_file(tmp_path / "pairs.txt", ("frame-000003.color.png", "frame-000003.color.png"),
                        ("frame-000003.color.png", "frame-000004.color.png"))
    out = tmp_path / "out"
    args = {
        "pairs": ["pairs", "exhaustive", "--dataset", references, "--queries", queries],
        "match": ["match", "--references", references, "--queries", queries, "--pairs", pairs, "--method", "sift"],
        "localize": ["localize", "--references", references, "--queries", queries, "--pairs", pairs, "--estimator", "identity"],
        "check-poses": ["dataset", "check-poses", references, "--queries", queries, "--pairs", pairs, "--matcher", "sift"],
    }[command]
    text = one_error(run(*args, "--output", out))
    name = "frame-000000.color.png"
    assert (f"{queries / name}: query and reference {references / name} are two images with one name {name} (and 5 more "
            "names like it), which pairs, maps and matches would take for one image: rename the images of one side") in text
    assert not out.exists()  # refused before any work
    # before: the pair of two images was dropped as a self-pair and features.h5 kept one entry for both


def test_a_query_that_is_the_reference_image_stays_a_self_pair(small_scene_dir, tmp_path):
    ds = load_dataset(small_scene_dir)
    K = ds["frame-000003.color.png"].K
    query_list = tmp_path / "queries.txt"  # a query list of the references' own images (COLMAP's +0.5 centre)
    query_list.write_text(f"frame-000003.color.png PINHOLE 160 120 {K[0, 0]} {K[1, 1]} {K[0, 2] + 0.5} {K[1, 2] + 0.5}\n")
    references, queries = load_references_and_queries(None, small_scene_dir, small_scene_dir, query_list)
    assert queries.names == ["frame-000003.color.png"]
    pairs = _pairs_file(tmp_path / "pairs.txt", ("frame-000003.color.png", "frame-000003.color.png"),
                        ("frame-000003.color.png", "frame-000004.color.png"))
    results = tmp_path / "results.txt"
    r = run("localize", "--references", small_scene_dir, "--queries", small_scene_dir, "--query-intrinsics", query_list,
            "--pairs", pairs, "--estimator", "identity", "--output", results)
    assert r.exit_code == 0, r.output
    (record,) = [json.loads(line) for line in records_path(results).read_text().splitlines()]
    assert record["query"] == "frame-000003.color.png"  # its one reference pair localized, the self-pair skipped
    # one folder given as references and as separate queries: the same images, no refusal, no self-pairs
    out = tmp_path / "p.txt"
    r = run("pairs", "exhaustive", "--dataset", small_scene_dir, "--queries", small_scene_dir, "--frame-step", 8, "--output", out)
    assert r.exit_code == 0, r.output
    assert len(read_pairs(out)) == 3 * 2


# ---------------------------------------------------------------------------------------------
# Item 4: two pairs whose hloc keys coincide ('/' and '-')


def test_two_pairs_with_one_store_key_are_refused_naming_the_file_both_lines_and_the_key(tmp_path):
    path = _pairs_file(tmp_path / "pairs.txt", ("q.png", "a/b.png"), ("q.png", "c.png"), ("q.png", "a-b.png"))
    with pytest.raises(DatasetError) as err:
        read_pairs(path)
    assert str(err.value) == (f"{path}: lines 1 (q.png a/b.png) and 3 (q.png a-b.png) are two pairs with one store key "
                              "q.png/a-b.png ('/' in names is '-' in keys, in either order): rename one of the images")
    _pairs_file(path, ("q.png", "a/b.png"), ("a-b.png", "q.png"))  # the stores also look a pair up reversed
    with pytest.raises(DatasetError, match="lines 1 \\(q.png a/b.png\\) and 2 \\(a-b.png q.png\\) are two pairs"):
        read_pairs(path)
    _pairs_file(path, ("q.png", "a/b.png"), ("q.png", "a/b.png"))  # one pair listed twice is one pair, as before
    assert read_pairs(path) == [("q.png", "a/b.png")] * 2
    _pairs_file(path, ("q.png", "r.png"), ("r.png", "q.png"))  # each image the other's query: two pairs, two keys
    assert read_pairs(path) == [("q.png", "r.png"), ("r.png", "q.png")]


@pytest.fixture
def slash_and_dash(small_scene_dir, tmp_path) -> Path:
    """A manifest dataset holding a/b.png and a-b.png (and q.png): two images whose hloc keys are one."""
    root = tmp_path / "manifest"
    ds = load_dataset(small_scene_dir)
    frames = []
    for frame, name in zip(ds.frames, ("q.png", "a/b.png", "a-b.png")):
        (root / name).parent.mkdir(parents=True, exist_ok=True)
        shutil.copy(frame.color_path, root / name)
        depth = f"depth/{name.replace('/', '_')}"
        (root / "depth").mkdir(exist_ok=True)
        shutil.copy(frame.depth_path, root / depth)
        K = frame.K
        frames.append({"color": name, "depth": depth, "K": [K[0, 0], K[1, 1], K[0, 2], K[1, 2]],
                       "pose": frame.cam_from_world.tolist()})
    (root / "manifest.json").write_text(json.dumps({"depth_scale": 0.001, "frames": frames}))
    return root


@pytest.mark.parametrize("stage", ["sift", "neurhal", "localize"])
def test_match_and_localize_refuse_a_pairs_file_whose_two_pairs_share_a_key(stage, slash_and_dash, tiny_weights, tmp_path):
    pairs = _pairs_file(tmp_path / "pairs.txt", ("q.png", "a/b.png"), ("q.png", "a-b.png"))
    out = tmp_path / "out.h5"
    args = {"sift": ["match", "--method", "sift"],
            "neurhal": ["match", "--weights", tiny_weights, "--resize", "96x72"],  # before: a traceback
            "localize": ["localize", "--estimator", "identity"]}[stage]
    text = one_error(run(*args, "--dataset", slash_and_dash, "--pairs", pairs, "--output", out))
    assert f"{pairs}: lines 1 (q.png a/b.png) and 2 (q.png a-b.png) are two pairs with one store key q.png/a-b.png" in text
    assert not out.exists()


def test_pairs_refuses_to_write_two_pairs_with_one_key(slash_and_dash, tmp_path):
    out = tmp_path / "pairs.txt"
    text = one_error(run("pairs", "exhaustive", "--dataset", slash_and_dash, "--output", out))
    assert f"{out}: pairs 1 (q.png a/b.png) and 2 (q.png a-b.png) are two pairs with one store key q.png/a-b.png" in text
    assert not out.exists()


# ---------------------------------------------------------------------------------------------
# Item 7: a text output never replaces a file of another kind


def _hdf5(path: Path) -> None:
    with h5py.File(path, "w") as f:
        f["keep"] = np.arange(3)


def _results(path: Path, scene: Path) -> None:
    """A real localize results file (identity poses) with its records beside it."""
    from neurhal_loc.localization import LocalizeOptions, localize

    ds = load_dataset(scene)
    localize(ds, ds, [(ds.names[1], ds.names[0]), (ds.names[2], ds.names[0])], path, LocalizeOptions("identity"))


def _report(path: Path, scene: Path) -> None:
    path.write_text("# query reference matches agreeing share coherent verdict matcher\n"
                    "frame-000002.color.png frame-000000.color.png 120 100 0.833 0.950 consistent sift\n")


FOREIGN = {  # name -> (what is there, the output's kind, the words that say what it is)
    "maps.h5": (lambda p, s: _hdf5(p), "a pairs file", "is an HDF5 file (a maps, matches or features store?)"),
    "nre.txt": (_results, "a pairs file", "is a localize results file (its records are in nre.txt.jsonl beside it)"),
    "nre.txt.jsonl": (lambda p, s: _results(Path(str(p)[: -len(".jsonl")]), s), "a check-poses report",
                      "is the records file of localize results (a JSON record per query)"),
    "features.h5": (lambda p, s: _hdf5(p), "a model validate output", "is an HDF5 file"),
    "report.txt": (_report, "a pairs file", "does not read as a pairs file (line 2 is not 'query reference')"),
    "pairs.txt": (lambda p, s: _pairs_file(p, ("a.png", "b.png")), "a check-poses report",
                  "does not read as a check-poses report (line 1 is not a check-poses line)"),
    "notes.json": (lambda p, s: p.write_text('{"notes": 1}'), "a model validate output",
                   "does not read as a model validate output (JSON without the keys weights, datasets)"),
}


@pytest.mark.parametrize("existing, command", [
    ("maps.h5", "pairs overlap"), ("nre.txt", "pairs exhaustive"), ("nre.txt.jsonl", "dataset check-poses"),
    ("features.h5", "model validate"), ("report.txt", "pairs exhaustive"), ("pairs.txt", "dataset check-poses"),
    ("notes.json", "model validate"),
])
def test_a_text_output_named_like_a_file_of_another_kind_is_refused_and_left_untouched(
        existing, command, small_scene_dir, tiny_weights, tmp_path):
    make, kind, what = FOREIGN[existing]
    out = tmp_path / existing
    make(out, small_scene_dir)
    before = {p.name: p.read_bytes() for p in tmp_path.iterdir() if p.is_file()}
    pairs = _pairs_file(tmp_path / "check.txt", ("frame-000002.color.png", "frame-000000.color.png"))
    before["check.txt"] = pairs.read_bytes()
    args = {
        "pairs overlap": ["pairs", "overlap", "--dataset", small_scene_dir, "--total", 3],
        "pairs exhaustive": ["pairs", "exhaustive", "--dataset", small_scene_dir, "--frame-step", 8],
        "dataset check-poses": ["dataset", "check-poses", small_scene_dir, "--pairs", pairs, "--matcher", "sift"],
        "model validate": ["model", "validate", small_scene_dir, "--weights", tiny_weights, "--pair-count", 2,
                           "--resize", "96x72", "--precision", "fp32"],
    }[command]
    text = one_error(run(*args, "--output", out))
    assert f"{out}: {what}" in text and f"it is not replaced by {kind}: give another --output, or remove it first" in text
    assert {p.name: p.read_bytes() for p in tmp_path.iterdir() if p.is_file()} == before  # nothing replaced or added


def test_a_text_output_replaces_a_file_of_its_own_kind_or_an_empty_one(small_scene_dir, tiny_weights, tmp_path):
    out = tmp_path / "pairs.txt"
    out.touch()  # empty: nothing to lose
    assert run("pairs", "exhaustive", "--dataset", small_scene_dir, "--frame-step", 8, "--output", out).exit_code == 0
    r = run("pairs", "overlap", "--dataset", small_scene_dir, "--total", 2, "--output", out)
    assert r.exit_code == 0, r.output
    assert len(read_pairs(out)) == 2
    report = tmp_path / "report.txt"
    for pairs in ([("frame-000002.color.png", "frame-000000.color.png")],
                  [("frame-000003.color.png", "frame-000001.color.png"), ("frame-000004.color.png", "frame-000002.color.png")]):
        r = run("dataset", "check-poses", small_scene_dir, "--pairs", write_pairs(tmp_path / "check.txt", pairs),
                "--matcher", "sift", "--output", report)
        assert r.exit_code == 0, r.output
    assert len(report.read_text().splitlines()) == 1 + 2
    validation = tmp_path / "V.json"
    for count in (1, 2):
        r = run("model", "validate", small_scene_dir, "--weights", tiny_weights, "--pair-count", count, "--resize", "96x72",
                "--precision", "fp32", "--output", validation)
        assert r.exit_code == 0, r.output
    assert json.loads(validation.read_text())["datasets"][str(small_scene_dir)]["pairs"] == 2


def test_synth_into_a_folder_that_holds_files_is_refused_and_leaves_it_as_it_was(tmp_path):
    scene = tmp_path / "scene"
    r = run("dataset", "synth", scene, "--frames", 3, "--size", "64x48")
    assert r.exit_code == 0, r.output
    before = {p.name: p.read_bytes() for p in scene.iterdir()}
    text = one_error(run("dataset", "synth", scene, "--frames", 2, "--size", "64x48", "--seed", 1))
    assert (f"{scene}: is not empty (it holds camera-intrinsics.txt, ...): dataset synth writes a scene into a new or empty "
            "folder, so that no frame of another scene is left beside its own") in text
    assert {p.name: p.read_bytes() for p in scene.iterdir()} == before
    empty = tmp_path / "empty"
    empty.mkdir()
    assert run("dataset", "synth", empty, "--frames", 2, "--size", "64x48").exit_code == 0


def test_synth_onto_a_file_or_under_one_is_one_line(tmp_path):
    file = tmp_path / "file"
    file.write_text("mine")
    text = one_error(run("dataset", "synth", file, "--frames", 2, "--size", "64x48"))
    assert f"{file}: is a file; dataset synth writes a scene into a new or empty folder" in text
    text = one_error(run("dataset", "synth", file / "room", "--frames", 2, "--size", "64x48"))
    assert f"{file}: is a file, so no folder {file / 'room'} can be made under it" in text
    assert file.read_text() == "mine"


def test_synth_into_a_read_only_folder_is_one_line(tmp_path):
    import subprocess
    import sys
    from types import SimpleNamespace

    from .privileges import as_a_user

    def run_as_a_user(*args):  # root writes into read-only folders: run the command without that power
        done = subprocess.run([*as_a_user(), str(Path(sys.executable).parent / "neurhal-loc"), *map(str, args)],
                              capture_output=True, text=True, timeout=300, env={**os.environ, "COLUMNS": "1000"})
        return SimpleNamespace(exit_code=done.returncode, output=done.stdout + done.stderr)

    folder = tmp_path / "ro"
    folder.mkdir()
    folder.chmod(0o555)
    try:
        assert f"{folder}: is not writable by this user" in one_error(run_as_a_user("dataset", "synth", folder, "--size", "64x48"))
        text = one_error(run_as_a_user("dataset", "synth", folder / "room", "--size", "64x48"))
        assert f"{folder / 'room'}: cannot be made or read (Permission denied)" in text
    finally:
        folder.chmod(0o755)


def test_a_scene_file_that_cannot_be_written_is_one_error_naming_it(tmp_path):
    out = tmp_path / "room"
    (out / "frame-000001.depth.png").mkdir(parents=True)  # what a read-only file or a full disk also gives: an OSError
    scene = SyntheticScene.generate(0, SceneConfig(frames=2, width=64, height=48))
    with pytest.raises(StoreWriteError, match=r"room/frame-000001.depth.png: cannot be written \(Is a directory\)"):
        scene.write(out)


# ---------------------------------------------------------------------------------------------
# Item 16: names that are not UTF-8, or hold whitespace or control characters


BAD_NAMES = {NOT_UTF8: "image name is not valid UTF-8: rename the file",
             "a b.png": "image name holds whitespace, which cuts a 'query reference' line of a pairs file: rename the file",
             "a\nb.png": "image name holds whitespace, which cuts a 'query reference' line of a pairs file: rename the file",
             "bell\a.png": "image name holds a control character: rename the file"}


@pytest.fixture
def dvmvs_with_bad_names(small_scene_dir, tmp_path) -> Path:
    """A DeepVideoMVS-layout dataset of 3 good images and one of each BAD_NAMES (poses in the names' sorted order)."""
    root = tmp_path / "dvmvs"
    (root / "images").mkdir(parents=True)
    (root / "depth").mkdir()
    ds = load_dataset(small_scene_dir)
    np.savetxt(root / "K.txt", ds.frames[0].K)
    names = sorted(["00000.png", "00001.png", "00002.png", *BAD_NAMES])
    for frame, name in zip(ds.frames, names):
        shutil.copy(frame.color_path, root / "images" / name)
        shutil.copy(frame.depth_path, root / "depth" / name)
    (root / "poses.txt").write_text("".join(" ".join(f"{v:.12g}" for v in invert_pose(f.cam_from_world).ravel()) + "\n"
                                            for f in ds.frames[: len(names)]))
    return root


def test_dataset_info_lists_frames_whose_names_no_pairs_file_can_hold_instead_of_crashing(dvmvs_with_bad_names):
    root = dvmvs_with_bad_names
    command = [sys.executable, "-m", "neurhal_loc.cli", "dataset", "info", str(root)]
    r = subprocess.run([*command, "--json"], capture_output=True, text=True, cwd=REPO)  # before: OpenCV's segfault
    assert r.returncode == 0, r.stderr
    report = json.loads(r.stdout)
    assert report["frames"] == 3
    problems = {problem: (n, examples) for problem, n, examples in report["problems"]}
    assert problems[BAD_NAMES[NOT_UTF8]] == (1, [str(root / "images" / "frame-\\xff.png")])  # printable, as \xNN
    assert problems[BAD_NAMES["a b.png"]][0] == 2
    assert str(root / "images" / "a\\nb.png") in problems[BAD_NAMES["a b.png"]][1]  # the newline written \n
    assert problems[BAD_NAMES["bell\a.png"]][0] == 1
    r = subprocess.run(command, capture_output=True, text=True, cwd=REPO, env={**os.environ, "COLUMNS": "300"})
    assert r.returncode == 0, r.stderr
    text = " ".join(r.stdout.split())
    assert "4 file(s) have problems" in text and BAD_NAMES[NOT_UTF8] in text and "frame-\\xff.png" in text


def test_pairs_of_a_dataset_with_such_names_hold_only_the_good_ones(dvmvs_with_bad_names, tmp_path):
    out = tmp_path / "pairs.txt"
    r = run("pairs", "exhaustive", "--dataset", dvmvs_with_bad_names, "--output", out)  # before: a traceback
    assert r.exit_code == 0, r.output
    names = {f"images/0000{i}.png" for i in range(3)}
    assert {n for pair in read_pairs(out) for n in pair} == names and len(read_pairs(out)) == 6


def _sevenscenes_folder_with_a_space(src: Path, root: Path) -> None:
    for seq, frames in (("seq 01", range(0, 2)), ("seq-02", range(2, 5))):
        (root / seq).mkdir(parents=True)
        shutil.copy(src / "camera-intrinsics.txt", root / seq)
        for i in frames:
            for part in ("color.png", "depth.png", "pose.txt"):
                shutil.copy(src / f"frame-{i:06d}.{part}", root / seq / f"frame-{i:06d}.{part}")


def _tum_with_a_name_not_utf8(src: Path, root: Path) -> None:
    write_tum(src, root)
    rgb = (root / "rgb.txt").read_bytes()
    first = rgb.split(b"\n")[3].split()[1]  # the first frame's rgb/<t>.png
    os.rename(root / os.fsdecode(first), root / os.fsdecode(b"rgb/\xff.png"))
    (root / "rgb.txt").write_bytes(rgb.replace(first, b"rgb/\xff.png"))  # before: a UnicodeDecodeError for the file


def _manifest_with_a_newline(src: Path, root: Path) -> None:
    ds = load_dataset(src)
    root.mkdir()
    frames = []
    for i, frame in enumerate(ds.frames[:3]):
        name = "new\nline.png" if i == 0 else f"{i}.png"
        shutil.copy(frame.color_path, root / name)
        K = frame.K
        frames.append({"color": name, "depth": str(frame.depth_path), "K": [K[0, 0], K[1, 1], K[0, 2], K[1, 2]],
                       "pose": frame.cam_from_world.tolist()})
    (root / "manifest.json").write_text(json.dumps({"frames": frames}))


@pytest.mark.parametrize("layout, build, frames, bad_name", [
    ("7scenes", _sevenscenes_folder_with_a_space, 3, "a b.png"),
    ("tum", _tum_with_a_name_not_utf8, 23, NOT_UTF8),
    ("manifest", _manifest_with_a_newline, 2, "a\nb.png"),
])
def test_every_layout_skips_a_frame_whose_name_no_pairs_file_can_hold(layout, build, frames, bad_name, small_scene_dir, tmp_path):
    root = tmp_path / layout
    build(small_scene_dir, root)
    ds = load_dataset(root)
    assert ds.layout == layout and len(ds) == frames
    assert {p.problem for p in ds.problems} == {BAD_NAMES[bad_name]}


def test_a_query_list_naming_an_image_not_utf8_skips_that_query(small_scene_dir, tmp_path):
    images = tmp_path / "images"
    images.mkdir()
    shutil.copy(small_scene_dir / "frame-000000.color.png", images / "ok.png")
    shutil.copy(small_scene_dir / "frame-000001.color.png", images / NOT_UTF8)
    (tmp_path / "q.txt").write_bytes(b"ok.png PINHOLE 160 120 140 140 80 60\nframe-\xff.png PINHOLE 160 120 140 140 80 60\n")
    queries = load_queries(images, tmp_path / "q.txt")
    assert queries.names == ["ok.png"] and [p.problem for p in queries.problems] == [BAD_NAMES[NOT_UTF8]]


@pytest.mark.parametrize("name", [NOT_UTF8, "a b.png", "a\nb.png", "tab\t.png"])
def test_the_pairs_writer_refuses_a_name_that_would_cut_or_garble_its_line(name, tmp_path):
    path = tmp_path / "pairs.txt"
    with pytest.raises(DatasetError) as err:
        write_pairs(path, [("q.png", "r.png"), (name, "r.png")])
    message = str(err.value)
    assert message.startswith(f"{path}: image name '") and message.endswith(": not written") and "\n" not in message
    assert not path.exists()


def test_images_are_decoded_from_bytes_so_no_path_reaches_opencv(small_scene_dir, tmp_path):
    """read_color and read_depth of files whose names are not UTF-8, in a child process: OpenCV's imread
    segfaulted on such a path."""
    for part in ("color", "depth"):
        shutil.copy(small_scene_dir / f"frame-000000.{part}.png", tmp_path / os.fsdecode(part.encode() + b"-\xff.png"))
    code = ("import os, sys; from pathlib import Path; from neurhal_loc.data.io import read_color, read_depth; "
            "d = Path(sys.argv[1]); print(read_color(d / os.fsdecode(b'color-\\xff.png')).shape, "
            "read_depth(d / os.fsdecode(b'depth-\\xff.png'), 0.001).shape)")
    r = subprocess.run([sys.executable, "-c", code, str(tmp_path)], capture_output=True, text=True, cwd=REPO)
    assert r.returncode == 0, r.stderr
    assert r.stdout.split() == ["(120,", "160,", "3)", "(120,", "160)"]
