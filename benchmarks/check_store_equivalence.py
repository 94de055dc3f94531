"""Do NRE poses from stored maps (maps.h5: sparse uint8 NLL, at most --max-cells per keypoint) match
those from the network's in-memory float32 maps? Recall at three thresholds for both, per pair.

    python benchmarks/check_store_equivalence.py DATASET PAIRS MAPS.h5 [--weights W]

MAPS.h5 must have been written by `match` on PAIRS with the same weights.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
import torch

from neurhal_loc.data import load_dataset
from neurhal_loc.geometry import invert_pose, lift, pose_errors, transform_points
from neurhal_loc.geometry import pixel_to_network
from neurhal_loc.matching import reference_keypoints
from neurhal_loc.model.weights import load_model
from neurhal_loc.stores.pairs import read_pairs
from neurhal_loc.pose.nre import NREEstimator, build_correspondences, correspondences_from_dense
from neurhal_loc.stores.maps import LATER_SETTINGS, MapsReader

THRESHOLDS = ((1.5, 20.0), (0.5, 10.0), (0.25, 5.0))


@torch.no_grad()
def in_memory(model, ref, query, size, grid_cell, layout):
    depth = ref.load_depth(size)
    pts = reference_keypoints(depth, grid_cell, layout, model.config.stride)  # where match put them
    src = torch.from_numpy(ref.load_color(size)).permute(2, 0, 1)[None].float() / 255
    tgt = torch.from_numpy(query.load_color(size)).permute(2, 0, 1)[None].float() / 255
    nll = (-model(src, tgt, torch.from_numpy(pts.astype(np.float32))[None], keypoint_chunk=512)[0]).numpy()
    to_ref = np.linalg.inv(pixel_to_network(ref.image_size, size))
    kps = pts @ to_ref[:2, :2].T + to_ref[:2, 2]
    d = depth[pts[:, 1].astype(int), pts[:, 0].astype(int)]
    X = transform_points(invert_pose(ref.cam_from_world), lift(kps, d, ref.K))
    plane = model.plane(size)
    Kp = plane.K_C @ pixel_to_network(query.image_size, size) @ query.K
    Kp4 = np.tile([Kp[0, 0], Kp[1, 1], Kp[0, 2], Kp[1, 2]], (len(X), 1))
    return correspondences_from_dense(X, Kp4, nll, float(np.log(plane.cells + 1)))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("dataset", type=Path)
    parser.add_argument("pairs", type=Path)
    parser.add_argument("maps", type=Path)
    parser.add_argument("--weights", type=Path, default=None)
    args = parser.parse_args()
    ds = load_dataset(args.dataset)
    model, _ = load_model(args.weights)
    est = NREEstimator()
    ok = {"stored": [], "memory": []}
    with MapsReader(args.maps) as reader:
        size = tuple(reader.attrs["network_size"])
        cell = int(reader.attrs.get("grid_cell", 8))
        # a store from before the layout was recorded has every grid point
        layout = reader.attrs.get("keypoint_layout", LATER_SETTINGS["keypoint_layout"])
        for q, r in read_pairs(args.pairs):
            if (q, r) not in reader:
                continue
            truth = ds[q].cam_from_world
            for kind, corr in [("stored", build_correspondences([reader.read(q, r)], [ds[r]], ds[q].K)),
                               ("memory", in_memory(model, ds[r], ds[q], size, cell, layout))]:
                res = est.estimate(corr)
                err = pose_errors(res.cam_from_world, truth) if res.cam_from_world is not None else (np.inf, np.inf)
                ok[kind].append([err[1] <= t and err[0] <= a for t, a in THRESHOLDS])
    for kind, rows in ok.items():
        rec = 100 * np.mean(rows, axis=0)
        print(f"{kind:7s} ({len(rows)} pairs): " + ", ".join(f"{t:g} m {a:g} deg: {v:.1f}%" for (t, a), v in zip(THRESHOLDS, rec)))
    diff = 100 * (np.mean(ok["stored"], axis=0) - np.mean(ok["memory"], axis=0))
    print("stored - memory (points): " + ", ".join(f"{d:+.1f}" for d in diff))


if __name__ == "__main__":
    main()
