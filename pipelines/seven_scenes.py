"""7-Scenes, scene by scene: queries from each scene's test sequences (TestSplit.txt), references
from its training sequences (TrainSplit.txt), pairs by overlap bins between them as in the paper;
NeurHal (NRE and LO-RANSAC) against the installed local matchers and the identity pose; a report
per scene and one over all scenes. Reruns resume.

    python pipelines/seven_scenes.py 7SCENES_ROOT OUT [--scenes chess,fire] [--pairs-per-scene 500]
"""

from __future__ import annotations

import argparse
import re
from pathlib import Path

from neurhal_loc.data import load_dataset
from neurhal_loc.errors import DatasetError

from scenes import Scene, add_common_arguments, compare_scenes, every_nth, installed_matchers, parse_root

def split_sequences(scene_dir: Path, split_file: str) -> set[str] | None:
    """Sequence folder names ('seq-01') listed in a split file ('sequence1' per line), None if absent."""
    path = scene_dir / split_file
    if not path.is_file():
        return None
    names = set()
    for number, line in enumerate(path.read_text().splitlines(), 1):
        if not line.strip():
            continue
        found = re.fullmatch(r"\s*sequence(\d+)\s*", line)
        if not found:
            raise DatasetError(path, f"line {number}: expected 'sequenceN', got {line.strip()!r}")
        names.add(f"seq-{int(found.group(1)):02d}")
    return names


def load_scene(scene_dir: Path, intrinsics: tuple[float, ...] | None, frame_step: int) -> Scene:
    test, train = split_sequences(scene_dir, "TestSplit.txt"), split_sequences(scene_dir, "TrainSplit.txt")
    if test is None or train is None:
        raise DatasetError(scene_dir, "TestSplit.txt and TrainSplit.txt are needed to tell queries from references")
    ds = load_dataset(scene_dir, "7scenes", intrinsics)  # after the split files: they are read in a moment
    sequence = lambda frame: frame.name.split("/")[0]  # noqa: E731
    queries = [f for f in ds.frames if sequence(f) in test]
    references = [f for f in ds.frames if sequence(f) in train]
    if not queries or not references:
        raise DatasetError(scene_dir, f"no frames in the test sequences {sorted(test)} or the training ones {sorted(train)}")
    return Scene(scene_dir.name, ds, every_nth(queries, frame_step), every_nth(references, frame_step))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("root", type=Path, help="folder holding the scene folders (chess/, fire/, ...)")
    parser.add_argument("out", type=Path)
    parser.add_argument("--scenes", default=None, help="comma-separated scene names (default: every scene folder)")
    parser.add_argument("--pairs-per-scene", type=int, default=500)
    parser.add_argument("--intrinsics", default=None,
                        help="fx,fy,cx,cy of the colour camera, the depth then read as registered to it (default: the "
                             "7-Scenes layout's own, colour 525,525,320,240 with each depth map registered from the "
                             "585 depth camera)")
    add_common_arguments(parser)
    args = parse_root(parser)
    intrinsics = tuple(float(v) for v in args.intrinsics.split(",")) if args.intrinsics else None
    if args.scenes:
        scene_dirs = [args.root / name for name in args.scenes.split(",")]
    else:
        scene_dirs = sorted(d for d in args.root.iterdir() if (d / "TestSplit.txt").is_file())
    if not scene_dirs:
        raise SystemExit(f"{args.root}: no scene folder with a TestSplit.txt")
    try:  # bad input or a folder of other settings: one line, as the CLI gives it
        scenes = [load_scene(d, intrinsics, args.frame_step) for d in scene_dirs]
        report = compare_scenes(scenes, args.out, args.pairs_per_scene, args.bins, args.weights, installed_matchers(),
                                args.iterations)
    except DatasetError as err:
        raise SystemExit(f"error: {err}") from None
    print(report.read_text())
    print(f"report over all scenes: {report}")


if __name__ == "__main__":
    main()
