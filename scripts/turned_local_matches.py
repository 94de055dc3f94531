"""A local matcher with NeurHal's rotation search, for a fair comparison on rolled cameras: each pair's query is
turned by the quarter turn `match --rotation-search` would choose (model/rotation.py, from the shipped weights'
XFeat trunk), described and matched there, and its keypoints turned back into the query's own pixels; the
matches go into an hloc-layout matches.h5 (+ features.h5) that `localize --matches` reads.

Each query must appear in one pair only (its features depend on its pair's turn), as in `pairs overlap` sets.

    python scripts/turned_local_matches.py DATASET PAIRS OUTPUT_MATCHES [--method xfeat]
"""

from __future__ import annotations

import argparse
from collections import Counter
from pathlib import Path

import numpy as np
import torch

from neurhal_loc.data import load_dataset
from neurhal_loc.matchers import MatcherSpec
from neurhal_loc.geometry import default_network_size
from neurhal_loc.model.rotation import SEARCH_HEIGHT, quarter_turn_scores, upright_quarter_turns
from neurhal_loc.model.weights import load_model
from neurhal_loc.naming import features_path_for
from neurhal_loc.stores.matches import FeatureMatchWriter
from neurhal_loc.stores.pairs import read_pairs


def unturned(points: np.ndarray, turns: int, image_size: tuple[int, int]) -> np.ndarray:
    """Pixels (N, 2) of an image turned ``turns`` quarter turns counter-clockwise (np.rot90) back into the
    untouched image of ``image_size`` (width, height): one turn sends (x, y) to (y, width - 1 - x)."""
    sizes = [image_size if j % 2 == 0 else image_size[::-1] for j in range(turns + 1)]
    for j in range(turns, 0, -1):
        width_before = sizes[j - 1][0]
        points = np.stack([width_before - 1 - points[:, 1], points[:, 0]], -1)
    return points


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("dataset", type=Path)
    parser.add_argument("pairs", type=Path)
    parser.add_argument("output", type=Path)
    parser.add_argument("--method", default="xfeat")
    args = parser.parse_args()
    ds = load_dataset(args.dataset)
    pairs = read_pairs(args.pairs)
    if len({q for q, _ in pairs}) != len(pairs):
        raise SystemExit(f"{args.pairs}: a query appears in more than one pair")
    model, _ = load_model(None, "cpu")
    matcher = MatcherSpec(args.method).build()
    writer = FeatureMatchWriter(features_path_for(args.output), args.output, settings={"resize": "native", "turned": True})
    turns_chosen = Counter()
    torch.set_grad_enabled(False)
    for q, r in pairs:
        query, ref = ds[q], ds[r]
        size = default_network_size(ref.image_size, None, model.config.stride, SEARCH_HEIGHT)  # as match searches
        image = lambda frame: torch.from_numpy(frame.load_color(size)).permute(2, 0, 1)[None].float().div(255)
        scores = quarter_turn_scores(model, image(ref), image(query), ref.load_depth(size), ref.intrinsics(size),
                                     query.intrinsics(size))
        turns = upright_quarter_turns(scores)
        turns_chosen[turns] += 1
        f_ref = matcher.extract(ref.load_color())
        f_query = matcher.extract(np.ascontiguousarray(np.rot90(query.load_color(), turns)))
        matches0, scores0 = matcher.match(f_query, f_ref)
        if not writer.has_features(r):
            writer.write_features(r, f_ref.keypoints, f_ref.scores, f_ref.descriptors, ref.image_size)
        writer.write_features(q, unturned(f_query.keypoints, turns, query.image_size), f_query.scores,
                              f_query.descriptors, query.image_size)
        writer.write_matches(q, r, matches0, scores0)
    writer.close()
    print(f"{len(pairs)} pairs matched; quarter turns chosen: {dict(sorted(turns_chosen.items()))}")


if __name__ == "__main__":
    main()
