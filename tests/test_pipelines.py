"""The multi-scene pipelines run as a user runs them (a subprocess), on small synthetic scenes
laid out as 7-Scenes and as ScanNet exports: per-scene reports and one pooled report."""

import csv
import json
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np

from .layout_writers import write_scannet

PIPELINES = Path(__file__).resolve().parents[1] / "pipelines"


def run_pipeline(script: str, *args) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, str(PIPELINES / script), *map(str, args)], capture_output=True, text=True,
                          timeout=900)


def seven_scenes_like(src: Path, root: Path, scene: str, test_split: str = "sequence2\n") -> Path:
    """The synthetic scene's first half as seq-01 (training), second half as seq-02 (test)."""
    scene_dir = root / scene
    frames = sorted(src.glob("frame-*.color.png"))
    half = len(frames) // 2
    for i, color in enumerate(frames):
        seq = scene_dir / ("seq-01" if i < half else "seq-02")
        seq.mkdir(parents=True, exist_ok=True)
        stem = color.name.removesuffix(".color.png")
        for suffix in (".color.png", ".depth.png", ".pose.txt"):
            shutil.copy(src / f"{stem}{suffix}", seq / f"{stem}{suffix}")
    (scene_dir / "TrainSplit.txt").write_text("sequence1\n")
    (scene_dir / "TestSplit.txt").write_text(test_split)
    return scene_dir


def pooled_rows(out: Path) -> list[dict]:
    with (out / "report" / "per_query.csv").open() as f:
        return list(csv.DictReader(f))


def test_seven_scenes_pipeline_queries_test_sequences_against_training_ones(small_scene_dir, tiny_weights, tmp_path):
    root = tmp_path / "7scenes"
    for scene in ("chess", "fire"):
        seven_scenes_like(small_scene_dir, root, scene)
    out = tmp_path / "out"
    # the synthetic scene's own intrinsics (the 7-Scenes default cameras are for its 640x480 Kinect frames)
    K = np.loadtxt(small_scene_dir / "camera-intrinsics.txt")
    done = run_pipeline("seven_scenes.py", root, out, "--pairs-per-scene", 3, "--frame-step", 1, "--weights", tiny_weights,
                        "--iterations", 200, "--intrinsics", f"{K[0, 0]},{K[1, 1]},{K[0, 2]},{K[1, 2]}")
    assert done.returncode == 0, done.stdout + done.stderr
    metrics = json.loads((out / "report" / "metrics.json").read_text())
    assert {"NeurHal+NRE", "NeurHal+LO-RANSAC", "SIFT+LO-RANSAC", "identity"} <= set(metrics["methods"])
    per_scene = {s: json.loads((out / s / "report" / "metrics.json").read_text()) for s in ("chess", "fire")}
    for method, entry in metrics["methods"].items():
        assert entry["queries"] == sum(m["methods"][method]["queries"] for m in per_scene.values())
    rows = pooled_rows(out)
    assert {r["query"].split("/")[0] for r in rows} == {"chess", "fire"}
    assert all(r["query"].split("/")[1] == "seq-02" for r in rows)  # queries from the test split
    assert all(ref.split("/")[1] == "seq-01" for r in rows for ref in r["references"].split())


def test_seven_scenes_pipeline_names_a_bad_split_file(small_scene_dir, tmp_path):
    root = tmp_path / "7scenes"
    seven_scenes_like(small_scene_dir, root, "chess", test_split="seq two\n")
    done = run_pipeline("seven_scenes.py", root, tmp_path / "out")
    assert done.returncode != 0
    assert "TestSplit.txt" in done.stderr and "line 1" in done.stderr and "Traceback" not in done.stderr


def test_scannet_pipeline_pools_its_scenes_and_skips_an_unreadable_one(small_scene_dir, tiny_weights, tmp_path):
    root = tmp_path / "scans_test"
    for name in ("scene0707_00", "scene0708_00"):
        write_scannet(small_scene_dir, root / name)
    (root / "scene0709_00" / "pose").mkdir(parents=True)  # exported without frames
    out = tmp_path / "out"
    done = run_pipeline("scannet.py", root, out, "--pairs", 6, "--frame-step", 1, "--weights", tiny_weights,
                        "--iterations", 200)
    assert done.returncode == 0, done.stdout + done.stderr
    assert "skipped" in done.stdout and "scene0709_00" in done.stdout
    rows = pooled_rows(out)
    assert {r["query"].split("/")[0] for r in rows} == {"scene0707_00", "scene0708_00"}
    metrics = json.loads((out / "report" / "metrics.json").read_text())
    assert metrics["methods"]["identity"]["queries"] == len({r["query"] for r in rows})


def test_pipelines_name_a_missing_dataset_folder(tmp_path):
    for script in ("seven_scenes.py", "scannet.py"):
        done = run_pipeline(script, tmp_path / "nowhere", tmp_path / "out")
        assert done.returncode != 0 and "nowhere: not a folder" in done.stderr and "Traceback" not in done.stderr
