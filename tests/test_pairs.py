"""Pairs files and the pair-selection methods, on synthetic and real data."""

import numpy as np
import pytest
from click.testing import CliRunner

from neurhal_loc.cli import main
from neurhal_loc.covisibility import grid_keypoints, label_keypoints, Label
from neurhal_loc.data import load_dataset
from neurhal_loc.errors import DatasetError
from neurhal_loc.geometry import camera_center, relative_pose
from neurhal_loc.covisibility import frame_overlaps
from neurhal_loc.pairs import exhaustive_pairs, overlap_bin_pairs, pose_pairs
from neurhal_loc.stores.pairs import read_overlaps, read_pairs, write_pairs


def test_pairs_file_round_trip_and_errors(tmp_path):
    path = write_pairs(tmp_path / "p.txt", [("q/a.png", "r/b.png"), ("q/c.png", "r/d.png")], [0.1, 0.25])
    assert read_pairs(path) == [("q/a.png", "r/b.png"), ("q/c.png", "r/d.png")]
    assert read_overlaps(str(path) + ".overlap") == {("q/a.png", "r/b.png"): 0.1, ("q/c.png", "r/d.png"): 0.25}
    (tmp_path / "empty.txt").write_text("# nothing\n\n")
    with pytest.raises(DatasetError, match="empty.txt: pairs file is empty"):
        read_pairs(tmp_path / "empty.txt")
    (tmp_path / "bad.txt").write_text("a b\nonly-one\n")
    with pytest.raises(DatasetError, match="bad.txt: line 2 is not 'query reference'"):
        read_pairs(tmp_path / "bad.txt")
    with pytest.raises(DatasetError, match="missing pairs file"):
        read_pairs(tmp_path / "none.txt")


def test_exhaustive_without_self_pairs():
    assert exhaustive_pairs(["a", "b"], ["a", "b", "c"]) == [("a", "b"), ("a", "c"), ("b", "a"), ("b", "c")]


def test_pose_pairs_are_nearest_within_the_angle_limit(small_scene_dir):
    ds = load_dataset(small_scene_dir)
    q = ds.frames[5]
    result = pose_pairs([q], ds.frames, top_k=3, max_angle_deg=45)
    assert len(result) == 3 and all(a == q.name and b != q.name for a, b in result)
    c = camera_center(q.cam_from_world)
    chosen = [ds[b] for _, b in result]
    dists = [np.linalg.norm(camera_center(f.cam_from_world) - c) for f in chosen]
    assert dists == sorted(dists)
    for f in chosen:
        assert f.cam_from_world[2, :3] @ q.cam_from_world[2, :3] >= np.cos(np.radians(45)) - 1e-9
    assert len(pose_pairs([q], ds.frames, top_k=50, max_angle_deg=1e-3)) == 0


def test_overlap_bins_hold_what_they_claim(small_scene_dir):
    ds = load_dataset(small_scene_dir)
    bins = (0.02, 0.2, 0.4, 0.8)
    result, overlaps = overlap_bin_pairs(ds.frames, ds.frames, total=12, bins=bins, seed=1)
    assert len(result) == 12
    queries = [q for q, _ in result]
    assert len(set(queries)) == len(queries)  # each query once
    counts, _ = np.histogram(overlaps, bins)
    assert counts.min() >= 3  # near-uniform over bins
    # recompute each pair's overlap at full resolution from the covisibility labels
    for (qn, rn), claimed in zip(result, overlaps):
        q, r = ds[qn], ds[rn]
        ratios = []
        for a, b in [(q, r), (r, q)]:
            da, db = a.load_depth(), b.load_depth()
            kps = grid_keypoints(da, cell=4)
            labels = label_keypoints(kps, da, a.K, db, b.K, relative_pose(b.cam_from_world, a.cam_from_world))
            ratios.append((labels == Label.IDENTIFIED).mean())
        assert min(ratios) == pytest.approx(claimed, abs=0.05)
        assert bins[0] - 0.02 <= min(ratios) <= bins[-1] + 0.05


def test_overlap_pairs_on_real_hololens(hololens_dir, tmp_path):
    out = tmp_path / "pairs.txt"
    result = CliRunner().invoke(main, ["pairs", "overlap", "--dataset", str(hololens_dir), "--total", "40",
                                       "--bins", "0.02,0.2,0.5,0.8", "--output", str(out)])
    assert result.exit_code == 0, result.output
    pairs = read_pairs(out)
    overlaps = read_overlaps(str(out) + ".overlap")
    assert len(pairs) == 40 and set(overlaps) == set(pairs)
    values = np.array(list(overlaps.values()))
    assert values.min() >= 0.02 and values.max() < 0.8
    assert np.histogram(values, [0.02, 0.2, 0.5, 0.8])[0].min() >= 13
    ds = load_dataset(hololens_dir)
    q, r = pairs[0]
    assert frame_overlaps([ds[q]], [ds[r]])[0, 0] == pytest.approx(overlaps[(q, r)], abs=1e-3)


def test_cli_exhaustive_with_prefixes(sun3d_dir, tmp_path):
    out = tmp_path / "pairs.txt"
    result = CliRunner().invoke(main, ["pairs", "exhaustive", "--dataset", str(sun3d_dir),
                                       "--query-prefix", "fragment-1", "--reference-prefix", "fragment-2", "--output", str(out)])
    assert result.exit_code == 0, result.output
    pairs = read_pairs(out)
    assert len(pairs) == 50 * 50 and all(q.startswith("fragment-1") and r.startswith("fragment-2") for q, r in pairs)
    result = CliRunner().invoke(main, ["pairs", "exhaustive", "--dataset", str(sun3d_dir), "--query-prefix", "nope",
                                       "--output", str(out)])
    assert result.exit_code == 2 and "no query left" in result.output
    result = CliRunner().invoke(main, ["pairs", "exhaustive", "--dataset", str(sun3d_dir), "--query-prefix", "fragment-1",
                                       "--reference-prefix", "fragment-2", "--frame-step", "5", "--output", str(out)])
    assert result.exit_code == 0, result.output
    frames_1 = sorted({q for q, _ in pairs})[::5]
    assert sorted({q for q, _ in read_pairs(out)}) == frames_1 and len(read_pairs(out)) == 10 * 10


def test_retrieval_finds_the_best_overlap_reference_on_real_data(hololens_dir, tmp_path):
    from neurhal_loc.retrieval import recall_of_best_overlap

    ds = load_dataset(hololens_dir)
    frames = ds.frames[::3]  # 63 frames keep the test short
    out = tmp_path / "pairs.txt"
    result = CliRunner().invoke(main, ["pairs", "retrieval", "--dataset", str(hololens_dir), "--top-k", "5",
                                       "--reference-list", str(write_names(tmp_path, frames)),
                                       "--query-list", str(write_names(tmp_path, frames)),
                                       "--cache", str(tmp_path / "global.h5"), "--output", str(out)])
    assert result.exit_code == 0, result.output
    pairs = read_pairs(out)
    assert len(pairs) == 5 * len(frames) and all(q != r for q, r in pairs)
    retrieved = {}
    for q, r in pairs:
        retrieved.setdefault(q, []).append(r)
    names = [f.name for f in frames]
    recall = recall_of_best_overlap(retrieved, frame_overlaps(frames, frames), names, names)
    assert recall[5] > 0.6 and recall[1] > 0.3  # random picks would give about 8% at 5
    assert (tmp_path / "global.h5").stat().st_size > 0


def write_names(tmp_path, frames):
    path = tmp_path / "names.txt"
    path.write_text("".join(f.name + "\n" for f in frames))
    return path


def test_cli_overlap_warns_before_a_long_scoring_and_suggests_a_frame_step(small_scene_dir, tmp_path, monkeypatch):
    import neurhal_loc.pairs as pairs_module

    monkeypatch.setattr(pairs_module, "OVERLAP_WARN_PAIRS", 100)  # the scene's 24 x 24 stands for millions
    monkeypatch.setattr(pairs_module, "OVERLAP_MAX_FRAMES", 5)
    result = CliRunner().invoke(main, ["pairs", "overlap", "--dataset", str(small_scene_dir), "--total", "3",
                                       "--output", str(tmp_path / "p.txt")])
    assert result.exit_code == 0, result.output
    text = " ".join(result.output.split())
    assert "scoring 24 x 24 pairs takes a while" in text and "--frame-step 5 would score 25" in text


def test_pairs_say_what_neurhal_match_will_cost_when_it_is_long(tmp_path):
    from neurhal_loc.pairs import PairsSummary

    lines = PairsSummary("overlap", 2500, 187, 187, wanted=2500, frame_size=(640, 480)).lines(tmp_path / "p.txt")
    assert lines[1] == ("NeurHal match takes about 44 min for these on 2 CPU cores at 640x480, about 1.06 s a 640x480 "
                        "pair (pass a smaller --total)")
    assert len(PairsSummary("overlap", 40, 40, 40, wanted=40, frame_size=(640, 480)).lines(tmp_path / "p.txt")) == 1
    smaller = PairsSummary("exhaustive", 2500, 50, 50, frame_size=(320, 240)).lines(tmp_path / "p.txt")
    assert "about 6 min" in smaller[1] and "--total" not in smaller[1]  # a quarter of the pixels: about an eighth of the time
