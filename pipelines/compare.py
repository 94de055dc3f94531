"""Whole-chain comparison on any RGB-D dataset the readers accept (7-Scenes scene, ScanNet scene
export, TUM sequence, DeepVideoMVS folder, manifest): pairs by overlap bins as in the paper, NeurHal
(NRE and LO-RANSAC) against SIFT (and XFeat, DISK+LightGlue when installed) and the identity
pose, then the report. Every stage resumes, so rerunning the same command continues.

    python pipelines/compare.py DATASET OUT [--pairs 2500] [--bins 0.02,0.1,...,0.8] [--frame-step N] [--weights W] [--layout L]
"""

from __future__ import annotations

import argparse
from pathlib import Path

from neurhal_loc.data import load_dataset
from neurhal_loc.demo import compare_methods
from neurhal_loc.errors import DatasetError
from neurhal_loc.pairs import overlap_bin_pairs, overlap_frame_step
from neurhal_loc.stores.pairs import write_pairs

from scenes import add_common_arguments, every_nth, installed_matchers


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("dataset", type=Path)
    parser.add_argument("out", type=Path)
    parser.add_argument("--layout", default=None)
    parser.add_argument("--intrinsics", default=None, help="fx,fy,cx,cy of the colour camera (7-Scenes needs none: its cameras are the layout's default)")
    parser.add_argument("--pairs", type=int, default=2500)
    add_common_arguments(parser, frame_step=None)
    args = parser.parse_args()
    try:
        compare(args)
    except DatasetError as err:  # bad input or a folder of other settings: one line, as the CLI gives it
        raise SystemExit(f"error: {err}") from None


def compare(args: argparse.Namespace) -> None:
    intrinsics = tuple(float(v) for v in args.intrinsics.split(",")) if args.intrinsics else None
    ds = load_dataset(args.dataset, args.layout, intrinsics)
    args.out.mkdir(parents=True, exist_ok=True)
    pairs_path = args.out / "pairs.txt"
    if not pairs_path.exists():
        step = args.frame_step or overlap_frame_step(len(ds.frames))
        frames = every_nth(ds.frames, step)
        print(f"scoring the overlap of {len(frames)} x {len(frames)} pairs (every {step}. of {len(ds.frames)} frames)")
        pairs, overlaps = overlap_bin_pairs(frames, frames, args.pairs, args.bins)
        write_pairs(pairs_path, pairs, overlaps)
        print(f"{len(pairs)} pairs over overlap bins {args.bins}")
    result = compare_methods(ds, args.out, pairs_path, args.weights, installed_matchers(), args.iterations)
    print((args.out / "report" / "report.md").read_text())
    print(f"report: {result['report']}")


if __name__ == "__main__":
    main()
