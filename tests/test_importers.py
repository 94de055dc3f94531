"""Importers, on files built exactly as SuperGlue's match_pairs.py, LoFTR's test.py and hloc write them,
with known matches that must come back at the right pixels."""


import h5py
import numpy as np
import pytest
from click.testing import CliRunner

from neurhal_loc.cli import main
from neurhal_loc.data import load_dataset
from neurhal_loc.stores.matches import read_matches

# Known correspondences at the 160x120 scene's own pixels (query, reference).
TRUE_Q = np.array([[10.0, 20.0], [80.0, 60.0], [150.0, 110.0]])
TRUE_R = np.array([[12.0, 25.0], [70.0, 55.0], [140.0, 100.0]])


@pytest.fixture
def setup(small_scene_dir, tmp_path):
    ds = load_dataset(small_scene_dir)
    q, r, other = ds.names[0], ds.names[1], ds.names[2]
    pairs = tmp_path / "pairs.txt"
    pairs.write_text(f"{q} {r}\n{q} {other}\n")
    return ds, q, r, other, pairs


def to_resized(pts, size=(160, 120), resized=(640, 480)):
    s = np.array(resized) / np.array(size)
    return (pts + 0.5) * s - 0.5


def run(args):
    return CliRunner().invoke(main, args)


def test_superglue_npz(setup, small_scene_dir, tmp_path):
    ds, q, r, other, pairs = setup
    out_dir = tmp_path / "dump_match_pairs"
    out_dir.mkdir()
    # match_pairs.py: keypoints in the 640x480 resized images; matches index keypoints1; -1 unmatched
    k0 = np.concatenate([to_resized(TRUE_Q), [[5.0, 5.0]]]).astype(np.float32)
    k1 = np.concatenate([[[300.0, 300.0]], to_resized(TRUE_R)]).astype(np.float32)
    # match_pairs.py names outputs by Path(name).stem of each image
    np.savez(out_dir / "frame-000000.color_frame-000001.color_matches.npz", keypoints0=k0, keypoints1=k1,
             matches=np.array([1, 2, 3, -1]), match_confidence=np.array([0.9, 0.8, 0.7, 0.0], np.float32))
    np.savez(out_dir / "unrelated_image_matches.npz", keypoints0=k0, keypoints1=k1, matches=np.array([-1] * 4),
             match_confidence=np.zeros(4, np.float32))
    res = run(["import", "superglue", str(out_dir), "--dataset", str(small_scene_dir), "--pairs", str(pairs),
               "--output", str(tmp_path / "m.h5")])
    assert res.exit_code == 0, res.output
    text = " ".join(res.output.split())
    assert "1 pairs imported" in text
    assert "1 pairs have no matches to import" in text and other in text
    assert "1 entries name no pair" in text and "unrelated_image_matches.npz" in text
    kq, kr, s = read_matches(tmp_path / "m.h5", tmp_path / "m-features.h5", q, r)
    np.testing.assert_allclose(kq, TRUE_Q, atol=1e-4)
    np.testing.assert_allclose(kr, TRUE_R, atol=1e-4)
    np.testing.assert_allclose(s, [0.9, 0.8, 0.7], atol=1e-3)


def test_loftr_dump_merges_dense_matches_and_reports_out_of_image(setup, small_scene_dir, tmp_path):
    ds, q, r, other, pairs = setup
    # LoFTR_pred_eval.npy: np.save of a list of dicts; pair_names as the dataset's relative names,
    # here given with a scene prefix and in the reference-first order
    mk_q = np.concatenate([TRUE_Q, TRUE_Q[:1] + 0.3, [[170.0, 10.0]]])  # a near-duplicate, and a point outside 160 px
    mk_r = np.concatenate([TRUE_R, TRUE_R[:1] + 0.2, [[20.0, 10.0]]])
    entries = [{"pair_names": (f"scene/{r}", f"scene/{q}"), "identifier": "x", "mkpts0_f": mk_r.astype(np.float32),
                "mkpts1_f": mk_q.astype(np.float32), "mconf": np.linspace(1, 0.5, len(mk_q)).astype(np.float32)}]
    path = tmp_path / "LoFTR_pred_eval.npy"
    np.save(path, np.array(entries, dtype=object), allow_pickle=True)
    res = run(["import", "loftr", str(path), "--dataset", str(small_scene_dir), "--pairs", str(pairs),
               "--output", str(tmp_path / "m.h5")])
    assert res.exit_code == 0, res.output
    text = " ".join(res.output.split())
    assert "1 pairs imported" in text and "1 matched points fall outside their image" in text
    kq, kr, _ = read_matches(tmp_path / "m.h5", tmp_path / "m-features.h5", q, r)
    with h5py.File(tmp_path / "m-features.h5", "r") as f:
        assert len(f[q]["keypoints"]) == 3  # the near-duplicate merged into its neighbour
    assert len(kq) == 3  # and its match with it
    np.testing.assert_allclose(kq[:3], TRUE_Q, atol=1e-4)
    np.testing.assert_allclose(kr[:3], TRUE_R, atol=1e-4)


def test_hloc_files(setup, small_scene_dir, tmp_path):
    ds, q, r, other, pairs = setup
    with h5py.File(tmp_path / "feats-superpoint.h5", "w") as f:
        for name, kps in [(q, TRUE_Q), (r, TRUE_R), (other, TRUE_R)]:
            g = f.create_group(name)
            g.create_dataset("keypoints", data=kps.astype(np.float32))
            g.create_dataset("descriptors", data=np.zeros((256, len(kps)), np.float16))
            g.create_dataset("image_size", data=np.array([160, 120]))
    with h5py.File(tmp_path / "matches-superglue.h5", "w") as f:
        # reference first, under the old '_' key, int16 as hloc wrote it
        g = f.create_group(f"{r.replace('/', '-')}_{q.replace('/', '-')}")
        g.create_dataset("matches0", data=np.array([0, 1, 2], np.int16))
        g.create_dataset("matching_scores0", data=np.array([0.5, 0.6, 0.7], np.float16))
    res = run(["import", "hloc", "--hloc-features", str(tmp_path / "feats-superpoint.h5"), "--hloc-matches",
               str(tmp_path / "matches-superglue.h5"), "--dataset", str(small_scene_dir), "--pairs", str(pairs),
               "--output", str(tmp_path / "m.h5")])
    assert res.exit_code == 0, res.output
    assert "1 pairs have no matches" in " ".join(res.output.split())
    kq, kr, _ = read_matches(tmp_path / "m.h5", tmp_path / "m-features.h5", q, r)
    np.testing.assert_allclose(kq, TRUE_Q, atol=1e-4)
    np.testing.assert_allclose(kr, TRUE_R, atol=1e-4)


def test_an_interrupted_import_leaves_the_finished_file_and_a_rerun_rebuilds_it(setup, small_scene_dir, tmp_path,
                                                                                monkeypatch):
    from neurhal_loc.stores.matches import FeatureMatchWriter

    ds, q, r, other, pairs = setup
    out_dir = tmp_path / "dump_match_pairs"
    out_dir.mkdir()
    k0, k1 = to_resized(TRUE_Q).astype(np.float32), to_resized(TRUE_R).astype(np.float32)

    def dump(confidence: float) -> None:
        for ref in ("frame-000001", "frame-000002"):  # both pairs of the pairs file
            np.savez(out_dir / f"frame-000000.color_{ref}.color_matches.npz", keypoints0=k0, keypoints1=k1,
                     matches=np.array([0, 1, 2]), match_confidence=np.full(3, confidence, np.float32))

    args = ["import", "superglue", str(out_dir), "--dataset", str(small_scene_dir), "--pairs", str(pairs),
            "--output", str(tmp_path / "m.h5")]
    dump(0.9)
    assert run(args).exit_code == 0
    before = (tmp_path / "m.h5").read_bytes(), (tmp_path / "m-features.h5").read_bytes()

    dump(0.5)  # a new import of other matches, interrupted after its first pair
    write_matches, calls = FeatureMatchWriter.write_matches, []

    def interrupted_on_the_second_pair(self, *a):
        calls.append(1)
        if len(calls) == 2:
            raise KeyboardInterrupt  # as Ctrl-C in the middle of the import
        write_matches(self, *a)

    with monkeypatch.context() as m:
        m.setattr(FeatureMatchWriter, "write_matches", interrupted_on_the_second_pair)
        assert run(args).exit_code != 0
    assert len(calls) == 2
    assert ((tmp_path / "m.h5").read_bytes(), (tmp_path / "m-features.h5").read_bytes()) == before  # untouched

    assert run(args).exit_code == 0  # the rerun builds the files anew
    for ref in (r, other):
        kq, kr, s = read_matches(tmp_path / "m.h5", tmp_path / "m-features.h5", q, ref)
        np.testing.assert_allclose(kq, TRUE_Q, atol=1e-4)
        np.testing.assert_allclose(s, [0.5, 0.5, 0.5], atol=1e-3)
    assert not (tmp_path / "m.h5.partial").exists()
