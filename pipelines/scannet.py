"""ScanNet test scenes (python exporter output), scene by scene: pairs by overlap bins among each
scene's frames, the paper's total (2,500 pairs over 2%-80% overlap) split evenly over the scenes;
NeurHal (NRE and LO-RANSAC) against the installed local matchers and the identity pose; a report
per scene and one over all scenes. Reruns resume.

    python pipelines/scannet.py SCANS_TEST OUT [--scenes scene0707_00,...|--scene-list FILE] [--pairs 2500]
"""

from __future__ import annotations

import argparse
from pathlib import Path

from neurhal_loc.data import load_dataset
from neurhal_loc.errors import DatasetError

from scenes import Scene, add_common_arguments, compare_scenes, every_nth, installed_matchers, parse_root


def scene_names(root: Path, scenes: str | None, scene_list: Path | None) -> list[str]:
    if scenes:
        return scenes.split(",")
    if scene_list:
        if not scene_list.is_file():
            raise SystemExit(f"error: {scene_list}: missing scene list")
        return [line.strip() for line in scene_list.read_text().splitlines() if line.strip()]
    return sorted(d.name for d in root.iterdir() if (d / "pose").is_dir())


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("root", type=Path, help="folder of exported scenes (scene0707_00/ with color/ depth/ pose/ intrinsic/)")
    parser.add_argument("out", type=Path)
    parser.add_argument("--scenes", default=None, help="comma-separated scene names")
    parser.add_argument("--scene-list", type=Path, default=None, help="a file with one scene name per line (e.g. scannetv2_test.txt)")
    parser.add_argument("--pairs", type=int, default=2500, help="pairs in all, split evenly over the scenes")
    add_common_arguments(parser)
    args = parse_root(parser)
    names = scene_names(args.root, args.scenes, args.scene_list)
    if not names:
        raise SystemExit(f"{args.root}: no exported scene (a folder with pose/)")
    scenes = []
    for name in names:
        try:
            ds = load_dataset(args.root / name, "scannet")
        except DatasetError as err:  # one unreadable scene is reported, the others still run
            print(f"skipped: {err}")
            continue
        frames = every_nth(ds.frames, args.frame_step)
        scenes.append(Scene(name, ds, frames, frames))
    if not scenes:
        raise SystemExit("no readable scene")
    try:
        report = compare_scenes(scenes, args.out, max(1, args.pairs // len(scenes)), args.bins, args.weights,
                                installed_matchers(), args.iterations)
    except DatasetError as err:  # bad input or a folder of other settings: one line, as the CLI gives it
        raise SystemExit(f"error: {err}") from None
    print(report.read_text())
    print(f"report over all scenes: {report}")


if __name__ == "__main__":
    main()
