"""Scoring the visual overlap of all pairs of a sequence: batched covisibility against a per-pair loop.

Renders a synthetic sequence (depth only), then times ``covisibility_ratios`` on all N x N pairs
and, as the baseline measured in the same run, ``label_keypoints`` called pair by pair on a
sample of pairs (extrapolated to all pairs). Prints seconds and the speed-up ratio.

    python benchmarks/bench_covisibility.py [--frames 1000] [--size 160x120] [--cell 4]
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from neurhal_loc.covisibility import covisibility_ratios, grid_keypoints, label_keypoints
from neurhal_loc.data.synthetic import SceneConfig, SyntheticScene
from neurhal_loc.geometry import relative_pose


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=1000)
    parser.add_argument("--size", default="160x120")
    parser.add_argument("--cell", type=int, default=4, help="grid cell at this size (4 at 160x120 = 16 px at 640x480)")
    parser.add_argument("--baseline-pairs", type=int, default=400)
    args = parser.parse_args()
    w, h = (int(v) for v in args.size.split("x"))

    scene = SyntheticScene.generate(0, SceneConfig(frames=args.frames, width=w, height=h, loops=3.0))
    t0 = time.perf_counter()
    depths = [scene.render_depth(p) for p in scene.poses]
    render_s = time.perf_counter() - t0
    Ks = [scene.K] * args.frames
    poses = list(scene.poses)

    t0 = time.perf_counter()
    ratios = covisibility_ratios(depths, Ks, poses, cell=args.cell)
    batched_s = time.perf_counter() - t0

    rng = np.random.default_rng(0)
    pairs = rng.integers(0, args.frames, (args.baseline_pairs, 2))
    t0 = time.perf_counter()
    for i, j in pairs:
        kps = grid_keypoints(depths[i], args.cell)
        label_keypoints(kps, depths[i], scene.K, depths[j], scene.K, relative_pose(poses[j], poses[i]))
    per_pair_s = (time.perf_counter() - t0) / len(pairs)
    loop_s = per_pair_s * args.frames**2

    n_pairs = args.frames * (args.frames - 1) // 2
    overlap = np.minimum(ratios, ratios.T)[np.triu_indices(args.frames, 1)]
    print(f"frames {args.frames} at {w}x{h}, grid cell {args.cell} px, {n_pairs:,} pairs")
    print(f"render depth:        {render_s:8.1f} s")
    print(f"batched all pairs:   {batched_s:8.1f} s  ({args.frames**2 / batched_s:,.0f} directed pairs/s)")
    print(f"per-pair loop (est): {loop_s:8.1f} s  (from {len(pairs)} pairs, {per_pair_s * 1e3:.2f} ms each)")
    print(f"ratio loop / batched: {loop_s / batched_s:.1f}x")
    print("overlap histogram:", dict(zip(["<2%", "2-20%", "20-50%", "50-80%", ">80%"],
                                         np.histogram(overlap, [0, 0.02, 0.2, 0.5, 0.8, 1.01])[0].tolist())))


if __name__ == "__main__":
    main()
