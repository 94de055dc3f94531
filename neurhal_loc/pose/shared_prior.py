"""The prior that one pair's hidden keypoints share, divided out of their maps before NRE.

A keypoint's map is a posterior over where it lands in the query. Where the keypoint is hidden or out of view
(its map not peaked), much of that map is a prior every such keypoint of the pair shares: where hidden points
tend to land (for a learned hallucination, bands beyond the image's borders). NRE sums the keypoints' NLL as if
they were independent, so the shared part is counted once per keypoint, thousands of times a query. With the
stage 10 branch on TUM, NRE's lowest cost then lay at poses that put every keypoint on the shared mode (the camera
3-18 m from the reference, all projections within 2-9 cells of each other), thousands of nats below the true
pose's (docs/model-history.md, "The shared prior"). Dividing each hidden map by the pair's mean hidden map,
where that mean is above the uniform map, keeps what is particular to the keypoint.

Off the image only: those collapses all lay there, and in the image the mean of the hidden maps is mostly the union
of their own broad peaks over the overlap, not a shared prior (dividing by it there took the support of oracle maps
of sigma 0.8 cells, none peaked, from 347 keypoints to 15). The shipped stage 9 network puts the uniform map off
the image, where the division changes nothing.
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np

from ..stores.maps import PairMaps
from .nre import CONFIDENT_PEAK_NATS


def off_image_cells(pair: PairMaps, image_size: tuple[int, int]) -> np.ndarray:
    """(cells,) bool, row-major over the plane: the cells whose centres fall outside the query image (``image_size``
    (width, height) pixels, pixel-centre convention)."""
    W, H = pair.plane_size
    y, x = np.divmod(np.arange(W * H), W)
    pixels = (np.stack([x, y], 1) - pair.K_C[:2, 2]) @ np.linalg.inv(pair.K_C[:2, :2]).T
    w, h = image_size
    return (pixels[:, 0] < -0.5) | (pixels[:, 0] > w - 0.5) | (pixels[:, 1] < -0.5) | (pixels[:, 1] > h - 0.5)


def shared_prior_nats(pair: PairMaps, hidden: np.ndarray) -> np.ndarray:
    """(cells,) ln(prior / uniform) of the plane, at least 0: the prior is the mean of the ``hidden`` keypoints'
    maps, each cell not stored read as that map's leftover mass spread evenly over its unstored cells (a map with
    no stored cell, a pruned keypoint's, is the uniform map)."""
    W, H = pair.plane_size
    cells = W * H
    rows = np.flatnonzero(hidden)
    counts = np.array([len(pair.cells_index[k]) for k in rows], dtype=np.int64)
    index = np.concatenate([pair.cells_index[k] for k in rows]).astype(np.int64)
    mass = np.exp(-np.concatenate([pair.cells_nll[k] for k in rows]).astype(np.float64))
    stored = np.bincount(np.repeat(np.arange(len(rows)), counts), mass, minlength=len(rows))
    leftover = np.clip(1.0 - stored, 0.0, 1.0) / np.maximum(cells - counts, 1)
    prior = (np.bincount(index, mass, minlength=cells) + leftover.sum()) / len(rows)
    return np.maximum(0.0, np.log(prior) + float(pair.log_omega)).astype(np.float32)


def divide_shared_prior(pair: PairMaps, image_size: tuple[int, int]) -> PairMaps:
    """``pair`` with each hidden keypoint's stored NLL raised by the shared prior's nats at its cells off the query
    image (``image_size``, the query's (width, height) pixels); a cell no longer above the uniform map is dropped.
    Peaked keypoints (CONFIDENT_PEAK_NATS), seen in the query, keep their maps. A pair with fewer than two hidden
    keypoints has no shared prior to tell apart: returned as it is."""
    peak = np.array([n.min() if len(n) else np.inf for n in pair.cells_nll])
    hidden = peak > CONFIDENT_PEAK_NATS
    if hidden.sum() < 2 or not any(len(pair.cells_index[k]) for k in np.flatnonzero(hidden)):
        return pair
    nats = np.where(off_image_cells(pair, image_size), shared_prior_nats(pair, hidden), np.float32(0.0))
    index, nll = list(pair.cells_index), list(pair.cells_nll)
    for k in np.flatnonzero(hidden):
        raised = nll[k] + nats[index[k]]
        kept = raised < pair.log_omega
        index[k], nll[k] = index[k][kept], raised[kept]
    return replace(pair, cells_index=index, cells_nll=nll)
