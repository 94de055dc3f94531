"""Seconds per query of the NRE estimator against LO-RANSAC (the baseline, same run), on maps of the
paper's size: a 640x480 query at stride 8 with gamma 0.5 (a 160x120 plane) and about 1,200 keypoints.

Maps are oracle maps of a synthetic scene (peaked at the true correspondents, 20% outliers), stored
in a maps.h5 first, so the timing includes reading the store as localize does.

    python benchmarks/bench_localize.py [--queries 5] [--iterations 5000]
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from neurhal_loc.data import load_dataset  # noqa: E402
from neurhal_loc.data.synthetic import SceneConfig, SyntheticScene  # noqa: E402
from neurhal_loc.geometry import pose_errors  # noqa: E402
from neurhal_loc.localization import LocalizeOptions, localize  # noqa: E402
from neurhal_loc.pairs import overlap_bin_pairs  # noqa: E402
from neurhal_loc.naming import records_path  # noqa: E402
from neurhal_loc.stores.results import read_results  # noqa: E402
from tests.test_pose import write_oracle_store  # noqa: E402


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--queries", type=int, default=5)
    parser.add_argument("--iterations", type=int, default=5000)
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        SyntheticScene.generate(1, SceneConfig(frames=24, width=640, height=480)).write(tmp / "scene")
        ds = load_dataset(tmp / "scene")
        pairs, _ = overlap_bin_pairs(ds.frames, ds.frames, args.queries, (0.2, 0.5, 0.8), seed=0)
        store = write_oracle_store(ds, pairs, tmp / "maps.h5", cell=16, network=(640, 480))  # the paper's 16 px grid
        import json

        rows = {}
        for est in ("nre", "lo-ransac"):
            out = tmp / f"{est}.txt"
            t0 = time.perf_counter()
            localize(ds, ds, pairs, out, LocalizeOptions(est, p3p_iterations=args.iterations, maps=store))
            wall = (time.perf_counter() - t0) / len(pairs)
            recs = [json.loads(l) for l in records_path(out).read_text().splitlines()]
            poses = read_results(out)
            errs = [pose_errors(poses[q], ds[q].cam_from_world) for q, _ in pairs if q in poses]
            kps = recs[0].get("keypoints") or recs[0].get("correspondences")
            rows[est] = wall
            print(f"{est:10s} {wall:6.3f} s/query (incl. reading maps)  keypoints/correspondences {kps}  "
                  f"localized {len(poses)}/{len(pairs)}  median error {np.median([e[0] for e in errs]):.2f} deg "
                  f"{np.median([e[1] for e in errs]):.3f} m")
        print(f"ratio NRE / LO-RANSAC: {rows['nre'] / rows['lo-ransac']:.1f}x")


if __name__ == "__main__":
    main()
