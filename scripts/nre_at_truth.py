"""Why NRE fails on a set of pairs: does its objective prefer a wrong pose to the true one, or does
the search miss the true one? And how far would maps that knew which keypoints are out of view go?

For each pair of PAIRS (with its .overlap beside it) whose overlap lies in --overlap, from the maps
of MAPS.h5 and the localize records of --results:

- the truncated NRE summed over the keypoints at the ground-truth pose and at the estimated one (a
  rejected pose counts: records keep it), and the pose refined from the truth: an objective lower at
  a wrong pose than at the truth is the maps' fault, not the search's;
- how many keypoints' argmax lies within 1.5 cells of the truth, in all and in the 20% most peaked
  (those P3P samples from);
- with --oracle-visibility, NRE rerun from scratch with every keypoint that the truth puts out of the
  query's view (or behind it) given the uniform map: an upper bound for a visibility estimate.

    python scripts/nre_at_truth.py DATASET MAPS.h5 PAIRS --results RESULTS.txt [--overlap 0,0.2] [--oracle-visibility]
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from neurhal_loc.data import load_dataset
from neurhal_loc.geometry import in_image, make_pose, pose_errors, project, qvec_to_rotmat, transform_points
from neurhal_loc.naming import records_path
from neurhal_loc.pose.nre import NREEstimator, build_correspondences, correspondences_from_dense, project_cells
from neurhal_loc.stores.maps import MapsReader
from neurhal_loc.stores.pairs import read_pairs
from neurhal_loc.stores.results import read_results

RIGHT = (1.5, 20.0)  # metres, degrees


def estimated_poses(results: Path) -> dict[str, np.ndarray]:
    """Each query's pose from a localize run, accepted or rejected (records keep rejected poses)."""
    poses = dict(read_results(results))
    for line in records_path(results).read_text().splitlines():
        rec = json.loads(line)
        if rec["query"] not in poses and rec.get("rejected_pose"):
            v = rec["rejected_pose"]
            poses[rec["query"]] = make_pose(qvec_to_rotmat(v[:4]), np.array(v[4:]))
    return poses


def right(pose: np.ndarray | None, truth: np.ndarray) -> bool:
    if pose is None:
        return False
    rot, trans = pose_errors(pose, truth)
    return trans <= RIGHT[0] and rot <= RIGHT[1]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("dataset", type=Path)
    parser.add_argument("maps", type=Path)
    parser.add_argument("pairs", type=Path)
    parser.add_argument("--results", type=Path, required=True, help="results.txt of localize --estimator nre on MAPS")
    parser.add_argument("--overlap", default="0,0.2", help="LOW,HIGH: only pairs in this overlap range")
    parser.add_argument("--oracle-visibility", action="store_true")
    args = parser.parse_args()
    low, high = (float(v) for v in args.overlap.split(","))
    overlaps = {}
    for line in Path(str(args.pairs) + ".overlap").read_text().splitlines():
        q, r, o = line.split()
        overlaps[(q, r)] = float(o)
    ds = load_dataset(args.dataset)
    poses = estimated_poses(args.results)
    estimator = NREEstimator()
    counts = {"pairs": 0, "estimate right": 0, "estimate wrong, truth costs more": 0}
    if args.oracle_visibility:
        counts["oracle right"] = 0
    with MapsReader(args.maps) as reader:
        for q, r in read_pairs(args.pairs):
            overlap = overlaps.get((q, r))
            if overlap is None or not low <= overlap < high or (q, r) not in reader:
                continue
            query, truth = ds[q], ds[q].cam_from_world
            c = build_correspondences([reader.read(q, r)], [ds[r]], query.K)
            at_truth, estimate = estimator.evaluate(c, truth), poses.get(q)
            cells, _ = project_cells(truth[:3, :3][None], truth[:3, 3][None], c.points3d, c.Kp)
            dense = c.dense_rows(np.arange(len(c.points3d)))
            flat = dense.reshape(len(dense), -1)
            W = c.plane_size[0]
            argmax = np.stack([flat.argmin(1) % W, flat.argmin(1) // W], 1)
            near = np.linalg.norm(argmax - cells[0], axis=1) <= 1.5
            top = np.argsort(flat.min(1), kind="stable")[: int(round(0.2 * len(flat)))]
            line = (f"{q} overlap {overlap:.3f}: NRE at truth {at_truth.cost:.0f} (support {at_truth.support}), "
                    f"argmax within 1.5 cells {int(near.sum())} of {len(near)} ({int(near[top].sum())} of the top {len(top)})")
            counts["pairs"] += 1
            if estimate is not None:
                at_estimate = estimator.evaluate(c, estimate)
                rot, trans = pose_errors(estimate, truth)
                line += f"; estimate {trans:.2f} m {rot:.1f} deg, NRE {at_estimate.cost:.0f}"
                counts["estimate right"] += right(estimate, truth)
                # a wrong pose the objective prefers to the truth: the maps' fault, not the search's
                counts["estimate wrong, truth costs more"] += not right(estimate, truth) and at_truth.cost > at_estimate.cost
            refined = estimator.refine(c, truth)
            rot, trans = pose_errors(refined, truth)
            line += f"; refined from the truth {trans:.2f} m {rot:.1f} deg"
            if args.oracle_visibility:
                uv, z = project(transform_points(truth, c.points3d), query.K)
                seen = (z > 0) & in_image(uv, query.image_size)
                nll = dense.copy()
                nll[~seen] = c.log_omega
                oracle = estimator.estimate(correspondences_from_dense(c.points3d, c.Kp, nll, c.log_omega)).cam_from_world
                counts["oracle right"] += right(oracle, truth)
                line += f"; oracle visibility ({int(seen.sum())} in view): {'right' if right(oracle, truth) else 'wrong'}"
            print(line)
    print(json.dumps(counts))


if __name__ == "__main__":
    main()
