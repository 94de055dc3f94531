"""evaluate on hand-made results with known errors."""

import json
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner

from neurhal_loc.cli import main
from neurhal_loc.data import load_dataset
from neurhal_loc.errors import DatasetError
from neurhal_loc.geometry import make_pose
from neurhal_loc.stores.pairs import write_pairs
from neurhal_loc.stores.results import format_pose_line, read_results
from tests.markdown_tables import table_problems


def rotated(pose, deg, shift_m):
    """pose with an extra rotation of ``deg`` about the camera's y axis and its centre moved by ``shift_m`` along x."""
    a = np.radians(deg)
    R = np.array([[np.cos(a), 0, np.sin(a)], [0, 1, 0], [-np.sin(a), 0, np.cos(a)]])
    out = make_pose(R, [0, 0, 0]) @ pose
    centre = -out[:3, :3].T @ out[:3, 3] + np.array([shift_m, 0, 0])
    out[:3, 3] = -out[:3, :3] @ centre
    return out


def test_recalls_and_errors_are_exact(small_scene_dir, tmp_path):
    ds = load_dataset(small_scene_dir)
    q = [f.name for f in ds.frames[:4]]
    r = [f.name for f in ds.frames[10:14]]
    pairs = list(zip(q, r))
    pairs_file = write_pairs(tmp_path / "pairs.txt", pairs, [0.03, 0.15, 0.35, 0.65])
    errors = [(1.0, 0.05), (8.0, 0.3), (30.0, 2.0)]  # the fourth query gets no pose
    lines = [format_pose_line(name, rotated(ds[name].cam_from_world, deg, m)) for name, (deg, m) in zip(q, errors)]
    (tmp_path / "a.txt").write_text("\n".join(lines) + "\n")
    (tmp_path / "b.txt").write_text(lines[0] + "\n")
    out = tmp_path / "report"
    res = CliRunner().invoke(main, ["evaluate", "--dataset", str(small_scene_dir), "--pairs", str(pairs_file),
                                    "--results", f"A={tmp_path / 'a.txt'}", "--results", f"B={tmp_path / 'b.txt'}",
                                    "--output-dir", str(out)])
    assert res.exit_code == 0, res.output
    metrics = json.loads((out / "metrics.json").read_text())
    a, b = metrics["methods"]["A"], metrics["methods"]["B"]
    assert a["localized"] == 3 and b["localized"] == 1 and a["queries"] == b["queries"] == 4
    assert a["1.5m_20deg"]["recall_all"] == pytest.approx(50.0)  # errors 1 and 8 deg pass, 30 deg and missing fail
    assert a["0.5m_10deg"]["recall_all"] == pytest.approx(50.0)
    assert a["0.25m_5deg"]["recall_all"] == pytest.approx(25.0)
    assert b["1.5m_20deg"]["recall_all"] == pytest.approx(25.0)
    # the curve: pairs with overlap 2%..x
    curve = dict(zip(metrics["curve_x"], a["1.5m_20deg"]["curve"]))
    assert curve[0.05] == pytest.approx(100.0) and curve[0.2] == pytest.approx(100.0)
    assert curve[0.4] == pytest.approx(200 / 3) and curve[0.8] == pytest.approx(50.0)
    assert a["median_rot_err_deg"] == pytest.approx(19.0)  # median of 1, 8, 30, inf
    assert b["median_rot_err_deg"] is None  # 3 of its 4 queries failed: no finite median
    rows = (out / "per_query.csv").read_text().splitlines()
    assert len(rows) == 1 + 8
    assert rows[1].split(",")[3] == "1.0000" and rows[1].split(",")[4] == "0.0500"
    assert metrics["max_overlap"] == pytest.approx(0.65)  # the plots' curves stop at the first x past it, 0.65
    for png in out.glob("recall_*.png"):
        assert png.stat().st_size > 5000
    assert len(list(out.glob("recall_*.png"))) == 5
    report = (out / "report.md").read_text()
    assert table_problems(report) == []
    assert "| A | 4 | 3 |" in report and "| B | 4 | 1 |" in report
    assert "| 19.00 |" in report and "| - | - |" in report and "inf" not in report  # B's medians: none
    # the header says what made the report: the dataset, the pairs, each method's results file
    assert str(small_scene_dir) in report and str(pairs_file) in report and f"- A: `{tmp_path / 'a.txt'}`" in report
    wq = metrics["worst_25"]
    assert wq["pairs"] == 1 and wq["subsets"]["B"]["A"] == pytest.approx(100.0)
    assert "not shown, 1 pairs there" in report  # a quarter of 1 pair says nothing


def test_the_report_names_each_methods_estimator_weights_and_thresholds(small_scene_dir, tiny_weights, tmp_path):
    """localize's settings file beside each results file: the report's header names the estimator, the weights id
    of the maps and the thresholds that decided the poses; the maps table's ln|Omega| does not break its row."""
    from neurhal_loc.localization import LocalizeOptions, localize
    from neurhal_loc.matching import MatchOptions, match_pairs
    from neurhal_loc.pairs import overlap_bin_pairs

    ds = load_dataset(small_scene_dir)
    pairs, overlaps = overlap_bin_pairs(ds.frames, ds.frames, 3, (0.2, 0.5, 0.8), seed=0)
    pairs_file = write_pairs(tmp_path / "pairs.txt", pairs, overlaps)
    maps = tmp_path / "maps.h5"
    match_pairs(ds, ds, pairs, maps, MatchOptions(weights=tiny_weights, rotation_search=False))
    localize(ds, ds, pairs, tmp_path / "nre.txt", LocalizeOptions("nre", p3p_iterations=200, maps=maps,
                                                                   min_confident_share=0.25))
    res = CliRunner().invoke(main, ["evaluate", "--dataset", str(small_scene_dir), "--pairs", str(pairs_file),
                                    "--results", f"NRE={tmp_path / 'nre.txt'}", "--maps", str(maps),
                                    "--output-dir", str(tmp_path / "report")])
    assert res.exit_code == 0, res.output
    report = (tmp_path / "report" / "report.md").read_text()
    header = next(line for line in report.splitlines() if line.startswith("- NRE:"))
    assert "estimator nre" in header and "min_confident_share 0.25" in header and "maps_weights_id " in header
    assert "ransac_min_inlier_ratio" not in header  # LO-RANSAC's thresholds do not decide NRE's poses
    assert table_problems(report) == []  # every table renders, with its header's cells in each row
    maps_header = next(line for line in report.splitlines() if line.startswith("| task |"))
    assert maps_header.count("|") - maps_header.count("\\|") == 8  # 7 columns: the escaped pipes are text


def test_malformed_results_line_is_named(tmp_path):
    bad = tmp_path / "r.txt"
    bad.write_text("img.png 1 0 0 0 0 0 0\nimg2.png 1 0 0\n")
    with pytest.raises(DatasetError, match="r.txt: line 2 is not 'name qw qx qy qz tx ty tz'"):
        read_results(bad)


@pytest.mark.parametrize("values, says", [("nan 0 0 0 0 0 0", "line 2 holds a value that is not a finite number"),
                                          ("1 0 0 0 inf 0 0", "line 2 holds a value that is not a finite number"),
                                          ("0 0 0 0 1 2 3", "line 2 has a zero quaternion, which is no rotation")])
def test_a_results_line_of_the_right_form_but_no_pose_says_why(values, says, tmp_path):
    bad = tmp_path / "r.txt"
    bad.write_text(f"img.png 1 0 0 0 0 0 0\nimg2.png {values}\n")
    with pytest.raises(DatasetError, match=f"r.txt: {says}: 'img2.png {values}'"):
        read_results(bad)


def _evaluate(dataset, tmp_path, results: Path):
    ds = load_dataset(dataset)
    pairs_file = write_pairs(tmp_path / "pairs.txt", [(ds.names[0], ds.names[5]), (ds.names[1], ds.names[6])])
    return CliRunner(env={"COLUMNS": "1000"}).invoke(main, [  # wide: the log's warning lines stay whole
        "evaluate", "--dataset", str(dataset), "--pairs", str(pairs_file), "--results", f"X={results}",
        "--output-dir", str(tmp_path / "report")])


def test_a_store_or_binary_file_given_as_results_is_one_line_naming_it(small_scene_dir, tmp_path):
    import h5py

    with h5py.File(tmp_path / "matches.h5", "w") as f:
        f["matches0"] = np.arange(3)
    (tmp_path / "poses.bin").write_bytes(bytes(range(256)))
    for name, kind in (("matches.h5", "an HDF5 file (maps.h5 or matches.h5?)"), ("poses.bin", "a binary file")):
        res = _evaluate(small_scene_dir, tmp_path, tmp_path / name)
        assert res.exit_code == 2 and "Traceback" not in res.output and "UnicodeDecodeError" not in res.output, res.output
        errors = [line for line in res.output.splitlines() if line.startswith("error:")]
        assert errors == [f"error: {tmp_path / name}: is not a results text but {kind}: results come from localize "
                          "('name qw qx qy qz tx ty tz' per line)"], res.output


def test_an_empty_results_file_is_scored_0_with_a_warning_naming_it(small_scene_dir, tmp_path):
    empty = tmp_path / "empty.txt"
    empty.write_text("")
    res = _evaluate(small_scene_dir, tmp_path, empty)
    assert res.exit_code == 0, res.output
    assert f"{empty}: results file holds no pose: method X is scored 0 on all 2 queries" in res.output
    metrics = json.loads((tmp_path / "report" / "metrics.json").read_text())
    assert metrics["methods"]["X"]["localized"] == 0


def test_a_settings_file_beside_results_that_is_not_an_object_is_read_as_naming_nothing(small_scene_dir, tmp_path):
    """evaluate reads the settings beside a results file only to name them in the report: one that is not an
    object (written by another tool) names none, and the poses are still scored."""
    ds = load_dataset(small_scene_dir)
    results = tmp_path / "r.txt"
    results.write_text(format_pose_line(ds.names[0], ds[ds.names[0]].cam_from_world) + "\n")
    (tmp_path / "r.txt.settings.json").write_text("[1, 2]")
    res = _evaluate(small_scene_dir, tmp_path, results)
    assert res.exit_code == 0, res.output
    metrics = json.loads((tmp_path / "report" / "metrics.json").read_text())
    assert metrics["methods"]["X"]["localized"] == 1 and metrics["source"]["methods"]["X"] == {"results": str(results)}


def test_local_matcher_correspondences_per_task_are_exact(small_scene_dir, tmp_path):
    from neurhal_loc.covisibility import Label, label_keypoints
    from neurhal_loc.evaluation import matcher_correspondence_metrics
    from neurhal_loc.geometry import relative_pose, warp
    from neurhal_loc.stores.matches import FeatureMatchWriter

    ds = load_dataset(small_scene_dir)
    q, r = ds.names[0], ds.names[1]
    ref, query = ds[r], ds[q]
    T = relative_pose(query.cam_from_world, ref.cam_from_world)
    grid = np.stack(np.meshgrid(np.arange(8, 160, 16), np.arange(8, 120, 16)), -1).reshape(-1, 2).astype(np.float64)
    depth = ref.load_depth()
    labels = label_keypoints(grid, depth, ref.K, query.load_depth(ref.image_size), query.intrinsics(ref.image_size), T)
    kr = grid[labels == Label.IDENTIFIED][:5]  # five reference keypoints visible in the query
    assert len(kr) == 5
    uv, _ = warp(kr, depth[kr[:, 1].astype(int), kr[:, 0].astype(int)], ref.K, query.K, T)
    kq = uv[:3] + np.array([[0.0, 0.0], [3.0, 4.0], [20.0, 0.0]])  # matches 5 px and 20 px off but the first
    writer = FeatureMatchWriter(tmp_path / "m-features.h5", tmp_path / "m.h5")
    writer.write_features(q, kq, np.ones(3), np.zeros((3, 4)), query.image_size)
    writer.write_features(r, kr, np.ones(5), np.zeros((5, 4)), ref.image_size)
    writer.write_matches(q, r, np.array([0, 1, 2], np.int32), np.ones(3, np.float32))  # query keypoint i <-> reference i
    writer.close()
    m = matcher_correspondence_metrics(ds, [(q, r), (ds.names[2], r)], tmp_path / "m.h5", tmp_path / "m-features.h5")
    assert m["pairs"] == 1  # the second pair has no matches in the file: skipped
    identified = m["tasks"]["identified"]
    assert identified["keypoints"] == 5 and identified["matched"] == 3
    assert identified["matched_share"] == pytest.approx(0.6)
    assert identified["error_px_median"] == pytest.approx(5.0, abs=1e-4)
    assert identified["right_share"] == pytest.approx(2 / 3)  # within 8 px: 0 and 5 px, not 20
    assert m["tasks"]["outpainted"]["keypoints"] == 0 and m["tasks"]["outpainted"]["matched_share"] is None


def test_the_figures_default_keypoints_are_peaked_and_spread_over_the_reference():
    """Three of the most peaked keypoints, not three neighbours: the farthest from each other among the quarter
    most peaked."""
    from neurhal_loc.plots import default_keypoints
    from neurhal_loc.stores.maps import PairMaps

    keypoints = np.array([[x, y] for y in range(0, 100, 10) for x in range(0, 100, 10)], np.float32)  # 100 on a grid
    best = np.linspace(0.1, 5.0, 100)  # keypoint i's best NLL: the first ones most peaked
    pm = PairMaps("k", "q", "r", keypoints, np.ones(100, np.float32), np.eye(3), (16, 12), 5.3,
                  [np.array([0], np.uint32)] * 100, [np.array([b], np.float32) for b in best])
    chosen = default_keypoints(pm)
    assert chosen[0] == 0 and len(set(chosen)) == 3 and all(i < 25 for i in chosen)  # among the quarter most peaked
    spread = min(np.linalg.norm(keypoints[a] - keypoints[b]) for a in chosen for b in chosen if a != b)
    assert spread >= 20  # rows 0-2 of the grid hold the 25 most peaked: the picks sit at their ends, not side by side


def test_evaluate_drops_no_input_without_a_word(small_scene_dir, tiny_weights, tmp_path):
    """Issue 32 item 21: a query posed twice, one name for two files and another pairs file's results are
    refused naming the file; maps for part of the pairs are a warning; a method name with | keeps its row."""
    from neurhal_loc.matching import MatchOptions, match_pairs

    ds = load_dataset(small_scene_dir)
    q = [f.name for f in ds.frames[:4]]
    pairs = list(zip(q, [f.name for f in ds.frames[10:14]]))
    pairs_file = write_pairs(tmp_path / "pairs.txt", pairs, [0.1, 0.2, 0.3, 0.4])
    lines = [format_pose_line(name, ds[name].cam_from_world) for name in q]

    def run(*args):
        return CliRunner().invoke(main, ["evaluate", "--dataset", str(small_scene_dir), "--pairs", str(pairs_file),
                                         *args, "--output-dir", str(tmp_path / "report")])

    twice = tmp_path / "twice.txt"
    twice.write_text("\n".join(lines + [lines[1]]) + "\n")
    r = run("--results", f"A={twice}")
    assert r.exit_code == 2 and f"{twice}: line 5 gives query {q[1]} a second pose (the first is on line 2)" in " ".join(r.output.split()), r.output
    good = tmp_path / "good.txt"
    good.write_text("\n".join(lines) + "\n")
    r = run("--results", f"A={good}", "--results", f"A={twice}")
    assert r.exit_code == 2 and "the name 'A' is given twice" in r.output, r.output
    other = tmp_path / "other.txt"
    other.write_text(format_pose_line("seq-02/frame-000001.color.png", ds[q[0]].cam_from_world) + "\n")
    r = run("--results", f"A={other}")
    assert r.exit_code == 2 and "none of its 1 poses is for a query of" in " ".join(r.output.split()), r.output
    maps = tmp_path / "maps.h5"
    match_pairs(ds, ds, pairs[:2], maps, MatchOptions(weights=tiny_weights, rotation_search=False))
    r = run("--results", f"a|b={good}", "--maps", str(maps))
    assert r.exit_code == 0, r.output
    assert "maps.h5 holds the maps of 2 of the 4 pairs" in " ".join(r.output.split()), r.output  # the log wraps
    report = (tmp_path / "report" / "report.md").read_text()
    assert "| a\\|b | 4 | 4 |" in report and table_problems(report) == []


def test_a_second_evaluate_into_one_folder_is_refused_while_the_first_runs_and_told_when_it_replaces(
        small_scene_dir, tmp_path):
    """Issue 32 item 9: one evaluate per report folder at a time; a later run with other methods says whose report
    it replaces."""
    from neurhal_loc.stores.lock import OutputLock

    ds = load_dataset(small_scene_dir)
    q = [f.name for f in ds.frames[:3]]
    pairs_file = write_pairs(tmp_path / "pairs.txt", list(zip(q, [f.name for f in ds.frames[10:13]])), [0.1, 0.2, 0.3])
    results = tmp_path / "r.txt"
    results.write_text("\n".join(format_pose_line(name, ds[name].cam_from_world) for name in q) + "\n")
    out = tmp_path / "report"

    def run(name):
        return CliRunner().invoke(main, ["evaluate", "--dataset", str(small_scene_dir), "--pairs", str(pairs_file),
                                         "--results", f"{name}={results}", "--output-dir", str(out)])

    assert run("A").exit_code == 0
    holder = OutputLock(out / "report")  # as a first evaluate still writing
    try:
        r = run("B")
        assert r.exit_code == 2 and "being written by another process" in r.output, r.output
    finally:
        holder.release()
    r = run("B")
    assert r.exit_code == 0 and "held the report of A; it is replaced by this one's (B)" in " ".join(r.output.split()), r.output
    assert set(json.loads((out / "metrics.json").read_text())["methods"]) == {"B"}
    assert not list(out.glob("*.lock"))
