"""Outpainting from the maps' own motion (model/outpainting.py): maps of the form v * peak + (1 - v) *
uniform, whose visible keypoints move by a known homography, get their out-of-view keypoints' mass where
that motion puts them; visible keypoints keep their maps; too few visible keypoints leave the maps alone;
the store's truncated maps outpaint as the dense ones do."""

import math

import numpy as np
import pytest
import torch

from neurhal_loc.model.outpainting import map_visibility, outpainted_log_maps, outpainted_nll
from neurhal_loc.model.plane import MapPlane
from neurhal_loc.stores.maps import MapsReader, MapsWriter

PLANE = MapPlane.for_image((128, 96), 8, 0.5)  # 16x12 image cells padded to 32x24
# reference pixel -> plane cell: the query sees the reference 6 cells to the right and 1 cell down, so its
# right six columns and bottom row fall off the query image but stay on the plane; keypoints land on cell
# centres (the maps' peaks are whole cells, and a fit to them extrapolated far is only as good as they are)
MOTION = np.array([[1 / 8, 0.0, 13.5], [0.0, 1 / 8, 6.5], [0.0, 0.0, 1.0]])


def keypoints_and_truth() -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Reference keypoints (N, 2) on an 8 px grid, their true plane cells (N, 2), whether each is in the query image."""
    gx, gy = np.meshgrid(np.arange(4, 128, 8), np.arange(4, 96, 8))
    kps = np.stack([gx.ravel(), gy.ravel()], 1).astype(np.float64)
    cells = kps @ MOTION[:2, :2].T + MOTION[:2, 2]
    (px, py), (fw, fh) = PLANE.pad, PLANE.feature_size
    seen = (cells[:, 0] > px - 0.5) & (cells[:, 0] < px + fw - 0.5) & (cells[:, 1] > py - 0.5) & (cells[:, 1] < py + fh - 0.5)
    return kps, cells, seen


def mixture_maps(cells: np.ndarray, seen: np.ndarray, v: float, rng, wrong_share: float = 0.1) -> torch.Tensor:
    """(N, H, W) log maps v * peak + (1 - v) * uniform for the keypoints in view (a share of them peaked at a
    random cell, as a network's wrong matches), the uniform map for the rest."""
    W, H = PLANE.size
    gy, gx = np.mgrid[0:H, 0:W]
    centres = cells.copy()
    wrong = rng.random(len(cells)) < wrong_share
    centres[wrong] = rng.uniform([0, 0], [W - 1, H - 1], (wrong.sum(), 2))
    d2 = (gx[None] - centres[:, 0, None, None]) ** 2 + (gy[None] - centres[:, 1, None, None]) ** 2
    peak = np.exp(-d2 / (2 * 0.6**2))
    peak /= peak.sum((1, 2), keepdims=True)
    uniform = 1.0 / (W * H)
    p = np.where(seen[:, None, None], v * peak + (1 - v) * uniform, uniform)
    return torch.from_numpy(np.log(p).astype(np.float32))


def read_at(log_maps: torch.Tensor, cells: np.ndarray) -> np.ndarray:
    """Log-probability of each map at its nearest cell to ``cells``."""
    ix = np.rint(cells).astype(int)
    return log_maps[np.arange(len(cells)), ix[:, 1], ix[:, 0]].numpy()


def test_out_of_view_keypoints_land_where_the_visible_ones_move():
    rng = np.random.default_rng(0)
    kps, cells, seen = keypoints_and_truth()
    assert 40 < seen.sum() < len(seen) - 40  # both kinds, plenty of each
    log_maps = mixture_maps(cells, seen, 0.9, rng)
    out, H = outpainted_log_maps(log_maps, torch.from_numpy(kps.astype(np.float32)), PLANE)
    assert H is not None
    hidden = ~seen
    log_uniform = -math.log(PLANE.cells)
    # the out-of-view keypoints: from the uniform map to 1 nat and more above it at their true cell, and
    # their best cell within one cell of the truth
    assert np.allclose(read_at(log_maps[hidden], cells[hidden]), log_uniform, atol=1e-4)
    assert (read_at(out[hidden], cells[hidden]) > log_uniform + 1.0).mean() > 0.95
    W = PLANE.size[0]
    best = out[hidden].flatten(1).argmax(-1).numpy()
    assert (np.abs(np.stack([best % W, best // W], 1) - cells[hidden]).max(1) <= 1.0).mean() > 0.95
    # the visible keypoints keep their peaks, each map still sums to one (up to the floor that keeps a cell
    # possible where v is read a little low: 0.3% here)
    assert torch.equal(out[seen].flatten(1).argmax(-1), log_maps[seen].flatten(1).argmax(-1))
    assert torch.allclose(out.flatten(1).exp().sum(-1), torch.ones(len(out)), atol=0.01)


def test_visibility_is_read_off_the_map():
    rng = np.random.default_rng(1)
    _, cells, seen = keypoints_and_truth()
    v = map_visibility(mixture_maps(cells, seen, 0.7, rng, wrong_share=0.0).flatten(1))
    assert torch.allclose(v[torch.from_numpy(seen)], torch.tensor(0.7), atol=0.02)
    assert (v[torch.from_numpy(~seen)] < 1e-3).all()


def test_too_few_visible_keypoints_leave_the_maps_as_they_are():
    rng = np.random.default_rng(2)
    kps, cells, seen = keypoints_and_truth()
    few = seen & (np.cumsum(seen) <= 5)  # five keypoints in view: no fit is believed
    log_maps = mixture_maps(cells, few, 0.9, rng, wrong_share=0.0)
    out, H = outpainted_log_maps(log_maps, torch.from_numpy(kps.astype(np.float32)), PLANE)
    assert H is None and out is log_maps


def test_stored_maps_outpaint_as_the_dense_ones(tmp_path):
    """A maps.h5 keeps each map's cells above uniform (uint8 NLL), the rest read as ln(cells + 1): the
    out-of-view keypoints' outpainted peaks are the ones of the dense maps."""
    rng = np.random.default_rng(3)
    kps, cells, seen = keypoints_and_truth()
    log_maps = mixture_maps(cells, seen, 0.9, rng)
    settings = {"weights_id": "test", "model_config": {}, "gamma": 0.5, "network_size": list(PLANE.image_size),
                "plane_size": list(PLANE.size), "log_omega": float(np.log(PLANE.cells + 1)), "max_cells": 128, "grid_cell": 8}
    with MapsWriter(tmp_path / "maps.h5", settings) as store:
        store.write("q", "r", kps, np.ones(len(kps)), PLANE.K_C, (-log_maps).numpy())
    with MapsReader(tmp_path / "maps.h5") as reader:
        nll, H_stored = outpainted_nll(reader.read("q", "r"), reader.attrs)
    truncated = torch.from_numpy(-nll)
    dense, H_dense = outpainted_log_maps(log_maps, torch.from_numpy(kps.astype(np.float32)), PLANE)
    assert H_stored is not None
    assert np.allclose(H_stored / H_stored[2, 2], H_dense / H_dense[2, 2], atol=0.05)
    hidden = torch.from_numpy(~seen)
    assert torch.equal(truncated[hidden].flatten(1).argmax(-1), dense[hidden].flatten(1).argmax(-1))
    assert np.allclose(read_at(truncated[hidden], cells[~seen]), read_at(dense[hidden], cells[~seen]), atol=0.05)


def test_maps_off_the_plane_are_refused():
    with pytest.raises(ValueError, match="cells"):
        outpainted_log_maps(torch.zeros(3, 5, 5), torch.zeros(3, 2), PLANE)
