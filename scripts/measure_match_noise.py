"""Measure how a local matcher's matches scatter around the ground-truth warp: the sigma (pixels) and the
outlier share that localize's fused NRE uses to turn a match into a map (pose/match_terms.py).

For every match of the stored pairs whose reference keypoint has depth, the error is the distance between
the matched query pixel and the reference keypoint warped with the ground-truth depth and poses. The
errors are fitted by EM as a 2-D isotropic Gaussian (inliers) mixed with a uniform over the query image
(outliers). Run it on pairs whose ground truth was checked (dataset check-poses): drifted poses would
widen the Gaussian.

    python scripts/measure_match_noise.py DATASET --pairs PAIRS --matches MATCHES.h5
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from neurhal_loc.data import load_dataset
from neurhal_loc.errors import DatasetError
from neurhal_loc.geometry import relative_pose, warp
from neurhal_loc.naming import features_path_for
from neurhal_loc.stores.pairs import read_pairs
from neurhal_loc.stores.matches import read_matches


def match_errors(dataset, pairs, matches: Path) -> tuple[np.ndarray, float]:
    """(per-match 2-D error vectors in query pixels, query image area in pixels)."""
    features = features_path_for(matches)
    errors, area = [], None
    for q, r in pairs:
        try:
            kq, kr, _ = read_matches(matches, features, q, r)
        except DatasetError:
            continue
        query, ref = dataset[q], dataset[r]
        depth = ref.load_depth()
        h, w = depth.shape
        d = depth[np.clip(np.round(kr[:, 1]).astype(int), 0, h - 1), np.clip(np.round(kr[:, 0]).astype(int), 0, w - 1)]
        ok = np.isfinite(d) & (d > 0)
        uv, z = warp(kr[ok].astype(np.float64), d[ok], ref.intrinsics(), query.intrinsics(),
                     relative_pose(query.cam_from_world, ref.cam_from_world))
        front = z > 1e-6
        errors.append(kq[ok][front] - uv[front])
        area = float(query.image_size[0] * query.image_size[1])
    return np.concatenate(errors), area


def fit_gaussian_uniform(errors: np.ndarray, area: float, iterations: int = 200) -> tuple[float, float]:
    """EM for (1 - e) N(0, s^2 I) + e / area over 2-D errors: (s, e)."""
    d2 = (errors**2).sum(1)
    sigma2, outlier = 4.0, 0.5
    for _ in range(iterations):
        inlier_density = (1 - outlier) * np.exp(-d2 / (2 * sigma2)) / (2 * np.pi * sigma2)
        responsibility = inlier_density / (inlier_density + outlier / area)
        sigma2 = float((responsibility * d2).sum() / (2 * responsibility.sum()))
        outlier = float(1 - responsibility.mean())
    return float(np.sqrt(sigma2)), outlier


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("dataset", type=Path)
    parser.add_argument("--pairs", type=Path, required=True)
    parser.add_argument("--matches", type=Path, required=True)
    args = parser.parse_args()
    dataset = load_dataset(args.dataset)
    errors, area = match_errors(dataset, read_pairs(args.pairs), args.matches)
    sigma, outlier = fit_gaussian_uniform(errors, area)
    norm = np.linalg.norm(errors, axis=1)
    print(f"{len(errors)} matches with depth; error median {np.median(norm):.2f} px, "
          f"within 2/4/8 px {np.mean(norm <= 2):.3f}/{np.mean(norm <= 4):.3f}/{np.mean(norm <= 8):.3f}")
    print(f"Gaussian + uniform fit: sigma {sigma:.2f} px, outlier share {outlier:.3f} (query image {area:.0f} px^2)")


if __name__ == "__main__":
    main()
