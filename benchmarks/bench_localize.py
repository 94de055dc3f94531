"""Seconds per query of the NRE estimator, split into P3P initialisation and GNC refinement, against LO-RANSAC on
the maps' argmax (the baseline, same run and maps), at two planes: the shipped network's maps of real TUM fr1/rpy
pairs matched at 384x288 (a 96x72 plane) and at 640x480 (160x120), the keypoints on match's default layout (a
checkerboard of the 8 px grid); without ../shared/data, oracle maps of a synthetic 640x480 scene (peaked at the true
correspondents, 20% outliers) at both sizes. The maps are made first (not timed) and read from their maps.h5 as
localize does.

    python benchmarks/bench_localize.py [--queries 8] [--iterations 5000]
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from benchmarks.bench_match import bench_pairs  # noqa: E402
from neurhal_loc.data import load_dataset  # noqa: E402
from neurhal_loc.geometry import pose_errors  # noqa: E402
from neurhal_loc.localization import LocalizeOptions, localize  # noqa: E402
from neurhal_loc.matching import MatchOptions, match_pairs  # noqa: E402
from neurhal_loc.naming import records_path  # noqa: E402
from neurhal_loc.stores.results import read_results  # noqa: E402
from tests.test_pose import write_oracle_store  # noqa: E402

SIZES = ((384, 288), (640, 480))


def make_maps(ds, pairs, size, path: Path, real: bool) -> Path:
    if real:
        match_pairs(ds, ds, pairs, path, MatchOptions(network_size=size, grid_cell=8, precision="fp32"))
        return path
    return write_oracle_store(ds, pairs, path, cell=8, network=size)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--queries", type=int, default=8)
    parser.add_argument("--iterations", type=int, default=5000)
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        ds, pairs, source = bench_pairs(args.queries, tmp)
        real = source != "synthetic"
        print(f"{len(pairs)} queries of {source}, {'the shipped network' if real else 'oracle'} maps")
        for size in SIZES:
            store = make_maps(ds, pairs, size, tmp / f"maps-{size[0]}.h5", real)
            rows = {}
            for est in ("lo-ransac", "nre"):
                out = tmp / f"{est}-{size[0]}.txt"
                # every pose kept: the acceptance tests do not change what is timed
                options = LocalizeOptions(est, p3p_iterations=args.iterations, maps=store, min_support=0,
                                          min_support_fraction=0.0, min_confident_support=0, min_confident_share=0.0,
                                          ransac_min_inlier_ratio=0.0)
                t0 = time.perf_counter()
                localize(ds, ds, pairs, out, options)
                rows[est] = (time.perf_counter() - t0) / len(pairs)
                records = [json.loads(line) for line in records_path(out).read_text().splitlines()]
                poses = read_results(out)
                errors = np.array([pose_errors(poses[q], ds[q].cam_from_world) for q, _ in pairs if q in poses])
                line = f"  {est:9s} {rows[est]:6.3f} s/query (reading the maps included)"
                if est == "nre":
                    init = np.median([r["timings"]["init_s"] for r in records if "timings" in r])
                    refine = np.median([r["timings"]["refine_s"] for r in records if "timings" in r])
                    slowest = max(r["timings"]["total_s"] for r in records if "timings" in r)
                    line += (f", median init {init:.3f} s + refinement {refine:.3f} s, slowest {slowest:.2f} s, "
                             f"{np.median([r['keypoints'] for r in records]):.0f} keypoints")
                print(f"{size[0]}x{size[1]}:" if est == "lo-ransac" else "", end="\n" if est == "lo-ransac" else "")
                print(line + f"; right at (1.5 m, 20 deg): {int(((errors[:, 0] <= 20) & (errors[:, 1] <= 1.5)).sum())}"
                      f" of {len(pairs)}")
            print(f"  ratio NRE / LO-RANSAC: {rows['nre'] / rows['lo-ransac']:.1f}x")


if __name__ == "__main__":
    main()
