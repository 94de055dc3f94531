"""Seconds per query of NRE over maps and local-feature matches together (and ``auto``) against NRE on
the maps alone (the baseline, same run); the target is at most 1.5x. Maps of the paper's size (a
640x480 query at stride 8 with gamma 0.5, keypoints on a 16 px grid, about 1,200 per pair), oracle
maps of a synthetic scene with 20% outliers; matches at XFeat's budget for such a pair (``--matches``,
default 600, 30% of them outliers, 0.5 px noise), stored in a maps.h5 and a matches.h5 first, so the
timing includes reading the stores as localize does.

    python benchmarks/bench_fused.py [--queries 5] [--iterations 5000] [--matches 600]
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from dataclasses import replace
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
from tests.test_fused import corrupted, true_matches, write_pair_matches  # noqa: E402
from tests.test_pose import write_oracle_store  # noqa: E402


def distinct_frames(pairs):
    """Pairs whose frames appear in no other pair (a features.h5 holds one keypoint list per image)."""
    seen, kept = set(), []
    for q, r in pairs:
        if q not in seen and r not in seen:
            kept.append((q, r))
            seen |= {q, r}
    return kept


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--queries", type=int, default=5)
    parser.add_argument("--iterations", type=int, default=5000)
    parser.add_argument("--matches", type=int, default=600)
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        SyntheticScene.generate(1, SceneConfig(frames=40, width=640, height=480)).write(tmp / "scene")
        ds = load_dataset(tmp / "scene")
        pairs, _ = overlap_bin_pairs(ds.frames, ds.frames, 4 * args.queries, (0.3, 0.6, 0.9), seed=0)
        pairs = distinct_frames(pairs)[: args.queries]
        store = write_oracle_store(ds, pairs, tmp / "maps.h5", cell=16, network=(640, 480))  # the paper's 16 px grid
        rng = np.random.default_rng(0)
        matched = {}
        for q, r in pairs:
            kq, kr = true_matches(ds, q, r, args.matches, rng)
            matched[(q, r)] = (corrupted(kq + rng.normal(0, 0.5, kq.shape), ds, q, 0.3, rng), kr)
        matches = write_pair_matches(tmp / "matches.h5", ds, matched)
        rows = {}
        for name, options in [("nre maps", LocalizeOptions("nre", p3p_iterations=args.iterations)),
                              ("nre maps+matches", LocalizeOptions("nre", p3p_iterations=args.iterations, matches=matches)),
                              ("auto", LocalizeOptions("auto", p3p_iterations=args.iterations, matches=matches))]:
            out = tmp / f"{name.replace(' ', '-')}.txt"
            t0 = time.perf_counter()
            localize(ds, ds, pairs, out, replace(options, maps=store))
            wall = (time.perf_counter() - t0) / len(pairs)
            recs = [json.loads(line) for line in records_path(out).read_text().splitlines()]
            poses = read_results(out)
            errs = [pose_errors(poses[q], ds[q].cam_from_world) for q, _ in pairs if q in poses]
            rows[name] = wall
            print(f"{name:17s} {wall:6.3f} s/query (incl. reading stores)  keypoints {recs[0].get('keypoints')} "
                  f"matches {recs[0].get('matches')}  localized {len(poses)}/{len(pairs)}  median error "
                  f"{np.median([e[0] for e in errs]):.2f} deg {np.median([e[1] for e in errs]):.3f} m")
        print(f"ratio NRE maps+matches / NRE maps: {rows['nre maps+matches'] / rows['nre maps']:.2f}x (target <= 1.5x)")
        print(f"ratio auto / NRE maps: {rows['auto'] / rows['nre maps']:.2f}x")


if __name__ == "__main__":
    main()
