"""Calibrate the localize thresholds that belong to a set of weights, and store them in the checkpoint.

From localize records on pairs whose ground truth was checked (dataset check-poses), each query's
pose, accepted or rejected (records keep rejected poses), is scored against the ground truth; the
threshold chosen is the highest that still keeps ``--keep`` of the right poses (right: within
``--right`` metres and degrees). It is written into the checkpoint's "localize_defaults", which
match copies into maps.h5 and localize uses unless the user gives a value.

    python scripts/calibrate_thresholds.py DATASET --nre RESULTS.txt --argmax RESULTS.txt \
        --weights IN.pt --output OUT.pt [--keep 0.95] [--right 0.25,5] [--pairs CHECKED_PAIRS] [--network-height H] \
        [--nre-test confident-share|confident|share] [--hallucination-weight W]

NRE's test is one of three, the others stored as 0 (off): ``confident-share`` (default) calibrates the share of
the peaked keypoints that agree with the pose (localize --min-confident-share), which holds across network sizes;
``confident`` the count of confident keypoints at the pose (--min-confident-support), which grows with the
keypoints and the plane; ``share`` the share of supporting keypoints (--min-support-fraction), which fails
low-overlap queries whose few visible keypoints are all a right pose has. The NRE records must come from a
localize run that keeps every pose (every threshold 0) and records the statistic.

With ``--network-height`` (the height the results were matched at), that height becomes the weights'
default network height: match and model validate run them at it unless given --resize.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
import torch

from neurhal_loc.data import load_dataset
from neurhal_loc.geometry import make_pose, pose_errors, qvec_to_rotmat
from neurhal_loc.stores.pairs import read_pairs
from neurhal_loc.naming import records_path
from neurhal_loc.stores.results import read_results


# --nre-test: the record's statistic and the localize option it calibrates
NRE_TESTS = {"confident-share": ("confident_share", "min_confident_share"),
             "confident": ("confident_support", "min_confident_support"),
             "share": ("support_fraction", "min_support_fraction")}


def scored(dataset, results: Path, key: str, right: tuple[float, float], queries: set[str] | None) -> list[tuple[float, bool]]:
    """(threshold statistic, pose right?) for every query (of ``queries``) with a pose, accepted or rejected."""
    accepted = read_results(results)
    out = []
    for line in records_path(results).read_text().splitlines():
        rec = json.loads(line)
        if key not in rec or (queries is not None and rec["query"] not in queries):
            continue
        est = accepted.get(rec["query"])
        if est is None and rec.get("rejected_pose"):
            vector = rec["rejected_pose"]
            est = make_pose(qvec_to_rotmat(vector[:4]), np.array(vector[4:]))
        if est is None:
            continue
        rot, trans = pose_errors(est, dataset[rec["query"]].cam_from_world)
        out.append((float(rec[key]), trans <= right[0] and rot <= right[1]))
    return out


def choose(stats: list[tuple[float, bool]], keep: float) -> tuple[float, dict]:
    """The highest threshold keeping ``keep`` of the right poses, and what it keeps and fails."""
    right = np.array(sorted(v for v, ok in stats if ok))
    wrong = np.array([v for v, ok in stats if not ok])
    if len(right) == 0:
        raise SystemExit("no right pose among the records: nothing to calibrate on")
    threshold = float(right[int(np.floor((1 - keep) * len(right)))])
    return threshold, {"right": len(right), "right_kept": int((right >= threshold).sum()),
                       "wrong": len(wrong), "wrong_failed": int((wrong < threshold).sum())}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("dataset", type=Path)
    parser.add_argument("--nre", type=Path, required=True, help="results.txt of localize --estimator nre")
    parser.add_argument("--argmax", type=Path, required=True, help="results.txt of localize --estimator lo-ransac on the maps")
    parser.add_argument("--weights", type=Path, required=True)
    parser.add_argument("--output", type=Path, required=True)
    parser.add_argument("--keep", type=float, default=0.95)
    parser.add_argument("--right", default="0.25,5", help="metres,degrees of a right pose")
    parser.add_argument("--pairs", type=Path, default=None, help="only the queries of these pairs (e.g. those check-poses passed)")
    parser.add_argument("--nre-test", choices=tuple(NRE_TESTS), default="confident-share",
                        help="which NRE statistic is calibrated (the other is switched off)")
    parser.add_argument("--hallucination-weight", type=float, default=1.0,
                        help="the weight the NRE records were made with (localize --hallucination-weight): stored with the "
                             "test, which holds at that weight")
    parser.add_argument("--network-height", type=int, default=None,
                        help="the network height the results were matched at (match --resize): stored as the weights' "
                             "default, since the thresholds hold at that size")
    args = parser.parse_args()
    queries = {q for q, _ in read_pairs(args.pairs)} if args.pairs else None
    right = tuple(float(v) for v in args.right.split(","))
    ds = load_dataset(args.dataset)
    key, option = NRE_TESTS[args.nre_test]
    nre_threshold, support_counts = choose(scored(ds, args.nre, key, right, queries), args.keep)
    ratio, ratio_counts = choose(scored(ds, args.argmax, "inlier_ratio", right, queries), args.keep)
    ckpt = torch.load(args.weights, map_location="cpu", weights_only=True)
    nre_defaults = {"min_confident_support": 0, "min_confident_share": 0.0, "min_support_fraction": 0.0}
    # shares floored to 3 decimals: rounded up, the value could pass over the very pose that set it
    nre_defaults[option] = int(nre_threshold) if option == "min_confident_support" else float(np.floor(nre_threshold * 1000) / 1000)
    ckpt["localize_defaults"] = {**nre_defaults, "hallucination_weight": args.hallucination_weight,
                                 "argmax_min_inlier_ratio": float(np.floor(ratio * 1000) / 1000),
                                 "calibration": {"dataset": str(args.dataset), "pairs": str(args.pairs), "keep": args.keep, "right": list(right),
                                                 "nre_test": args.nre_test, "nre": support_counts, "argmax": ratio_counts,
                                                 "network_height": args.network_height}}
    if args.network_height:
        ckpt["network_height"] = args.network_height
    tmp = args.output.with_name(args.output.name + ".partial")
    torch.save(ckpt, tmp)
    tmp.replace(args.output)
    print(json.dumps(ckpt["localize_defaults"], indent=1))


if __name__ == "__main__":
    main()
