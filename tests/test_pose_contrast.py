"""The pose contrast (model/loss.py pose_contrast_loss): a pair's maps summed over its keypoints must prefer
the truth's cells to the same cells moved together, as a wrong pose moves them."""

import math

import pytest
import torch

from neurhal_loc.errors import DatasetError
from neurhal_loc.model.loss import moved_cells, pose_contrast_loss, read_log_maps
from neurhal_loc.train.config import config_from_dict

B, N, H, W = 2, 60, 24, 32


def _cells(seed: int = 0) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    return torch.rand(B, N, 2, generator=g) * torch.tensor([W - 1.0, H - 1.0])


def _blobs(centres: torch.Tensor, sigma: float) -> torch.Tensor:
    """Log maps (B, N, H, W), each a Gaussian blob at its keypoint's centre (B, N, 2)."""
    yy, xx = torch.meshgrid(torch.arange(H, dtype=torch.float32), torch.arange(W, dtype=torch.float32), indexing="ij")
    d2 = (xx - centres[..., 0, None, None]) ** 2 + (yy - centres[..., 1, None, None]) ** 2
    return torch.log_softmax((-d2 / (2 * sigma**2)).flatten(2), -1).view(B, N, H, W)


def test_maps_peaked_at_the_truth_cost_nothing_and_a_shared_bias_costs_much():
    cells, valid = _cells(), torch.ones(B, N, dtype=torch.bool)
    right, _ = pose_contrast_loss(_blobs(cells, 1.0), cells, valid, generator=torch.Generator().manual_seed(1))
    uniform = torch.full((B, N, H, W), -math.log(H * W))
    level, _ = pose_contrast_loss(uniform, cells, valid, generator=torch.Generator().manual_seed(1))
    biased = _blobs(torch.full((B, N, 2), 3.0), 2.0)  # every keypoint's map at one corner, whatever its truth
    wrong, compared = pose_contrast_loss(biased, cells, valid, generator=torch.Generator().manual_seed(1))
    assert right.item() < 1e-3
    assert level.item() == pytest.approx(math.log(2), abs=1e-5)  # no preference either way: softplus(0)
    assert wrong.item() > 10 * level.item() and compared == B * 4


def test_its_gradient_moves_shared_mass_towards_the_truth():
    """One step down the contrast's gradient on logits of a biased map lowers the mean NRE at the truth."""
    cells, valid = _cells(), torch.ones(B, N, dtype=torch.bool)
    logits = (_blobs(torch.full((B, N, 2), 3.0), 3.0) * 0.5).detach().requires_grad_(True)

    def truth_nre():
        return -read_log_maps(torch.log_softmax(logits.flatten(2), -1).view(B, N, H, W), cells).mean()

    before = truth_nre().item()
    loss, _ = pose_contrast_loss(torch.log_softmax(logits.flatten(2), -1).view(B, N, H, W), cells, valid,
                                 generator=torch.Generator().manual_seed(2))
    loss.backward()
    with torch.no_grad():
        logits -= 50.0 * logits.grad
    assert truth_nre().item() < before


def test_moved_cells_never_stay_on_the_truth():
    cells = _cells(3)
    moved = moved_cells(cells, (W, H), draws=64, min_move=3.0, generator=torch.Generator().manual_seed(4))
    assert moved.shape == (B, 64, N, 2)
    mean_move = (moved - cells[:, None]).norm(dim=-1).mean(-1)
    assert float(mean_move.min()) >= 1.0


def test_keypoints_off_the_plane_or_invalid_are_left_out():
    cells = _cells(5)
    valid = torch.zeros(B, N, dtype=torch.bool)
    loss, compared = pose_contrast_loss(_blobs(cells, 1.0), cells, valid)
    assert compared == 0 and loss.item() == 0.0
    nan_cells = cells.clone()
    nan_cells[:, : N // 2] = float("nan")  # no correspondent (behind the camera)
    loss, compared = pose_contrast_loss(_blobs(cells, 1.0), nan_cells, torch.ones(B, N, dtype=torch.bool))
    assert math.isfinite(loss.item()) and compared > 0


def test_reading_several_cells_per_map_equals_reading_them_one_by_one():
    maps = _blobs(_cells(6), 1.5)
    many = torch.rand(B, N, 3, 2, generator=torch.Generator().manual_seed(7)) * torch.tensor([W - 1.0, H - 1.0])
    one_by_one = torch.stack([read_log_maps(maps, many[:, :, k]) for k in range(3)], 2)
    assert torch.allclose(read_log_maps(maps, many), one_by_one)


def test_the_config_takes_its_weight_and_refuses_a_negative_one(tmp_path):
    base = {"model": {"architecture": "xfeat-lighterglue"}, "data": {"train": [{"path": str(tmp_path)}]}}
    cfg = config_from_dict({**base, "optim": {"pose_contrast_loss": 0.5}}, tmp_path / "c.toml")
    assert cfg.optim.pose_contrast_loss == 0.5
    with pytest.raises(DatasetError, match="pose_contrast_loss"):
        config_from_dict({**base, "optim": {"pose_contrast_loss": -1.0}}, tmp_path / "bad.toml")
