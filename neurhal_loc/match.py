"""The match stage: NeurHal correspondence maps for every pair of a pairs file, into a maps.h5 store.

Resumable (pairs already in the store are skipped), and a bad pair (unreadable image, reference
without valid depth, name not in the dataset) is reported and skipped, never the end of the batch.
"""

from __future__ import annotations

import logging
import time
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import numpy as np
import torch

from .covisibility import grid_keypoints
from .data.dataset import Dataset
from .errors import DatasetError, StoreWriteError
from .geometry import Size, scale_intrinsics
from .model.weights import load_model
from .stores.maps import MapsWriter

logger = logging.getLogger(__name__)


@dataclass
class MatchSummary:
    done: int = 0
    skipped: int = 0  # already in the store
    failed: dict[str, str] = field(default_factory=dict)  # pair key -> reason
    seconds: float = 0.0

    def failure_reasons(self) -> list[tuple[str, int]]:
        return Counter(self.failed.values()).most_common()


def _run_pairs(pairs, done: Callable[[str, str], bool], work: Callable[[str, str], None],
               progress: Callable[[int, int], None] | None) -> MatchSummary:
    """The batch loop both matchers share: skip finished pairs, record a bad pair's reason and go on."""
    summary = MatchSummary()
    started = time.perf_counter()
    for n, (q, r) in enumerate(pairs):
        if done(q, r):
            summary.skipped += 1
        else:
            try:
                work(q, r)
                summary.done += 1
            except StoreWriteError:
                raise  # the output cannot take more: stop, the store keeps what it has
            except DatasetError as err:
                summary.failed[f"{q} {r}"] = str(err)
                logger.warning("skipping pair %s %s: %s", q, r, err)
        if progress:
            progress(n + 1, len(pairs))
    summary.seconds = time.perf_counter() - started
    return summary


def _check_names(references: Dataset, queries: Dataset, q: str, r: str) -> None:
    if r not in references:
        raise DatasetError(references.root, f"reference {r} is not in the dataset")
    if q not in queries:
        raise DatasetError(queries.root, f"query {q} is not in the dataset")


def default_network_size(image_size: Size, trained_size: Size | None, stride: int) -> Size:
    """The training height at the image's aspect ratio, both sides multiples of the stride."""
    height = (trained_size or (256, 192))[1]
    w, h = image_size
    return int(round(w * height / h / stride)) * stride, height


def pixel_to_network(image_size: Size, network_size: Size) -> np.ndarray:
    """3x3 affine from image pixels to network-input pixels (pixel-centre convention)."""
    return scale_intrinsics(np.eye(3), image_size, network_size)


def match_pairs(
    references: Dataset,
    queries: Dataset,
    pairs: list[tuple[str, str]],
    output: str | Path,
    weights: str | Path | None = None,
    network_size: Size | None = None,
    grid_cell: int = 8,
    max_cells: int = 256,
    device: str = "cpu",
    progress: Callable[[int, int], None] | None = None,
) -> MatchSummary:
    """Write the maps of every (query, reference) pair into ``output``; returns what was done."""
    model, meta = load_model(weights, device)
    stride = model.config.stride
    first_ref = references[pairs[0][1]] if pairs[0][1] in references else references.frames[0]
    size = tuple(network_size) if network_size else default_network_size(first_ref.image_size, meta["image_size"], stride)
    plane = model.plane(size)
    settings = {
        "weights_id": meta["weights_id"],
        "model_config": meta["model_config"],
        "gamma": model.config.gamma,
        "network_size": list(size),
        "plane_size": list(plane.size),
        "log_omega": float(np.log(plane.cells + 1)),
        "max_cells": max_cells,
        "grid_cell": grid_cell,
    }
    with MapsWriter(output, settings) as store:
        return _run_pairs(pairs, lambda q, r: (q, r) in store,
                          lambda q, r: _match_one(model, store, references, queries, q, r, size, plane, grid_cell, device),
                          progress)


@torch.no_grad()
def _match_one(model, store, references: Dataset, queries: Dataset, q: str, r: str, size: Size, plane, grid_cell: int, device) -> None:
    _check_names(references, queries, q, r)
    ref, query = references[r], queries[q]
    if not ref.has_depth or not ref.has_pose:
        raise DatasetError(ref.color_path, "reference has no depth or no pose")
    depth = ref.load_depth(size)
    points = grid_keypoints(depth, grid_cell)
    if len(points) == 0:
        raise DatasetError(ref.depth_path, "reference has no valid depth at any keypoint")
    src = torch.from_numpy(ref.load_color(size)).permute(2, 0, 1)[None].float().div(255).to(device)
    tgt = torch.from_numpy(query.load_color(size)).permute(2, 0, 1)[None].float().div(255).to(device)
    kps = torch.from_numpy(points.astype(np.float32))[None].to(device)
    log_maps = model(src, tgt, kps, keypoint_chunk=512)[0]
    # keypoints back to reference pixels; K_C from query pixels through the network resize
    to_ref = np.linalg.inv(pixel_to_network(ref.image_size, size))
    keypoints = points @ to_ref[:2, :2].T + to_ref[:2, 2]
    d = depth[points[:, 1].astype(int), points[:, 0].astype(int)]
    K_C = plane.K_C @ pixel_to_network(query.image_size, size)
    store.write(q, r, keypoints, d, K_C, (-log_maps).cpu().numpy())


def features_path_for(matches_path: str | Path) -> Path:
    """Default features.h5 beside a matches.h5: NAME-features.h5."""
    p = Path(matches_path)
    return p.with_name(p.stem + "-features.h5")


def match_pairs_local(
    references: Dataset,
    queries: Dataset,
    pairs: list[tuple[str, str]],
    output: str | Path,
    matcher,
    features: str | Path | None = None,
    resize: Size | None = None,
    progress: Callable[[int, int], None] | None = None,
) -> MatchSummary:
    """Local-feature matches of every pair into hloc-layout matches.h5 (+ features.h5); resumable."""
    from .stores.matches import FeatureMatchWriter

    features = Path(features) if features else features_path_for(output)
    writer = FeatureMatchWriter(features, output)
    cache: dict = {}

    def describe(name: str, frame):
        """Features in the matcher's image (cached); written to features.h5 in the frame's own pixels."""
        if name not in cache:
            feats = matcher.extract(frame.load_color(resize))
            kps = feats.keypoints
            if resize:
                back = np.linalg.inv(pixel_to_network(frame.image_size, resize))
                kps = kps @ back[:2, :2].T + back[:2, 2]
            if not writer.has_features(name):
                writer.write_features(name, kps, feats.scores, feats.descriptors, frame.image_size)
            cache[name] = feats
        return cache[name]

    def work(q: str, r: str) -> None:
        _check_names(references, queries, q, r)
        writer.write_matches(q, r, *matcher.match(describe(q, queries[q]), describe(r, references[r])))

    complete = False
    try:
        summary = _run_pairs(pairs, writer.has_pair, work, progress)
        complete = True
    finally:
        writer.close(complete=complete)
    return summary
