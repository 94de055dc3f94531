"""The pose contrast against the estimator's own wrong poses (train/hard_negatives.py, model/loss.py
pose_contrast_loss): a training pair's maps go through what localize does with them, and a wrong pose found there
is the pair's negative."""

from __future__ import annotations

import csv
import math

import numpy as np
import pytest
import torch

from neurhal_loc.errors import DatasetError
from neurhal_loc.geometry import project, relative_pose, transform_points
from neurhal_loc.model.loss import pose_contrast_loss, read_log_maps
from neurhal_loc.model.plane import MapPlane
from neurhal_loc.train.config import config_from_dict
from neurhal_loc.train.data import build_sample, collate
from neurhal_loc.train.hard_negatives import estimator_negatives, training_estimator
from neurhal_loc.train.loop import train

from .test_train import tiny_config

SIZE = (256, 192)


def _blob_maps(centres: np.ndarray, plane: MapPlane, sigma: float = 0.7) -> torch.Tensor:
    """Log maps (1, N, H, W): a Gaussian blob at each keypoint's centre (N, 2) inside the plane, uniform elsewhere."""
    W, H = plane.size
    yy, xx = np.mgrid[0:H, 0:W].astype(np.float64)
    inside = plane.contains(centres)
    c = np.where(inside[:, None], centres, 0.0)
    d2 = (xx - c[:, 0, None, None]) ** 2 + (yy - c[:, 1, None, None]) ** 2
    logits = np.where(inside[:, None, None], -d2 / (2 * sigma**2), 0.0)
    return torch.log_softmax(torch.from_numpy(logits).float().flatten(1), -1).view(1, len(centres), H, W)


@pytest.fixture(scope="module")
def real_pair(hololens_dir):
    from neurhal_loc.data import load_dataset

    frames = load_dataset(hololens_dir).frames
    plane = MapPlane.for_image(SIZE, stride=8, gamma=0.5)
    sample = build_sample(frames[10], frames[14], SIZE, plane, 400, np.random.default_rng(0), grid_cell=8)
    return frames[10], frames[14], sample, plane


def test_maps_peaked_at_the_truth_give_no_negative_and_maps_of_another_pose_give_that_pose(real_pair):
    """Real frames: the estimator on oracle maps finds the truth (so the sample's 3D points and intrinsics agree
    with its cells); on maps drawn at another pose's cells it finds that pose, which is then the negative."""
    source, target, sample, plane = real_pair
    batch = collate([sample])
    estimator = training_estimator()
    none = estimator_negatives(_blob_maps(sample.cells, plane), batch, plane, estimator)
    assert torch.isnan(none).all()

    wrong = _cells_at_another_pose(source, target, sample, plane)
    found = estimator_negatives(_blob_maps(wrong, plane), batch, plane, estimator)[0].numpy()
    ok = sample.valid & plane.contains(wrong)
    assert ok.sum() > 100
    assert np.median(np.linalg.norm(found[ok] - wrong[ok], axis=1)) < 0.5
    assert np.median(np.linalg.norm(found[ok] - sample.cells[ok], axis=1)) > 3.0


def _cells_at_another_pose(source, target, sample, plane: MapPlane) -> np.ndarray:
    """The sample's keypoints' cells with the target camera turned 12 deg about its vertical axis and moved 0.3 m
    sideways."""
    turn = np.deg2rad(12.0)
    other = np.eye(4)
    other[:3, :3] = [[np.cos(turn), 0, np.sin(turn)], [0, 1, 0], [-np.sin(turn), 0, np.cos(turn)]]
    other[0, 3] = 0.3
    T = other @ relative_pose(target.cam_from_world, source.cam_from_world)
    uv, z = project(transform_points(T, sample.points3d.astype(np.float64)), target.intrinsics(SIZE))
    wrong = plane.pixel_to_cell(uv)
    wrong[~(z > 1e-6)] = np.nan
    return wrong


def test_a_pair_without_3d_points_has_no_negative(real_pair):
    """Maps that give a negative with the pair's 3D points give none without them (a homography pair's)."""
    source, target, sample, plane = real_pair
    maps = _blob_maps(_cells_at_another_pose(source, target, sample, plane), plane)
    batch = collate([sample])
    assert torch.isfinite(estimator_negatives(maps, batch, plane, training_estimator())).any()
    batch["points3d"][:] = float("nan")
    assert torch.isnan(estimator_negatives(maps, batch, plane, training_estimator())).all()


B, N, H, W = 2, 50, 20, 28


def _cells(seed: int) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    return 2 + torch.rand(B, N, 2, generator=g) * torch.tensor([W - 5.0, H - 5.0])


def _gauss(centres: torch.Tensor, sigma: float) -> torch.Tensor:
    yy, xx = torch.meshgrid(torch.arange(H, dtype=torch.float32), torch.arange(W, dtype=torch.float32), indexing="ij")
    d2 = (xx - centres[..., 0, None, None]) ** 2 + (yy - centres[..., 1, None, None]) ** 2
    return (-d2 / (2 * sigma**2)).flatten(2)


def test_the_contrast_is_low_for_maps_that_prefer_the_truth_high_for_maps_that_prefer_the_negative():
    truth, negative = _cells(0), _cells(1)
    valid, weights = torch.ones(B, N, dtype=torch.bool), torch.ones(B, N)
    at_truth = torch.log_softmax(_gauss(truth, 1.0), -1).view(B, N, H, W)
    at_negative = torch.log_softmax(_gauss(negative, 1.0), -1).view(B, N, H, W)
    right, pairs = pose_contrast_loss(at_truth, truth, negative, valid, weights)
    wrong, _ = pose_contrast_loss(at_negative, truth, negative, valid, weights)
    assert pairs == B and right.item() < 1e-3 and wrong.item() > 10
    # a pair with no negative (NaN cells) is left out, and a batch of none costs nothing
    half = negative.clone()
    half[1] = float("nan")
    assert pose_contrast_loss(at_negative, truth, half, valid, weights)[1] == 1
    none, count = pose_contrast_loss(at_negative, truth, torch.full_like(negative, float("nan")), valid, weights)
    assert count == 0 and none.item() == 0.0


def test_its_gradient_moves_the_maps_from_the_negative_to_the_truth():
    truth, negative = _cells(2), _cells(3)
    logits = (0.5 * _gauss(negative, 2.0)).view(B, N, H, W).detach().requires_grad_(True)
    valid, weights = torch.ones(B, N, dtype=torch.bool), torch.ones(B, N)

    def nre(cells):
        return -read_log_maps(torch.log_softmax(logits.flatten(2), -1).view(B, N, H, W), cells).mean().item()

    before = nre(truth), nre(negative)
    loss, _ = pose_contrast_loss(torch.log_softmax(logits.flatten(2), -1).view(B, N, H, W), truth, negative, valid,
                                 weights)
    loss.backward()
    with torch.no_grad():
        logits -= 5.0 * logits.grad / logits.grad.abs().max()
    assert nre(truth) < before[0] - 0.05 and nre(negative) > before[1] + 0.05


def test_keypoint_weights_decide_what_the_contrast_counts():
    """Keypoints weighted 0 (as the estimator weighs hidden ones at its hallucination weight 0) do not count."""
    truth, negative = _cells(4), _cells(5)
    valid = torch.ones(B, N, dtype=torch.bool)
    maps = torch.log_softmax(torch.cat([_gauss(truth[:, :25], 1.0), _gauss(negative[:, 25:], 1.0)], 1), -1)
    maps = maps.view(B, N, H, W)
    first, second = torch.zeros(B, N), torch.zeros(B, N)
    first[:, :25], second[:, 25:] = 1.0, 1.0
    assert pose_contrast_loss(maps, truth, negative, valid, first)[0].item() < 1e-3
    assert pose_contrast_loss(maps, truth, negative, valid, second)[0].item() > 10


def test_training_with_the_contrast_logs_it_and_its_temperature_must_be_positive(small_scene_dir, tmp_path):
    config = tiny_config(small_scene_dir)
    config.optim.pose_contrast_loss = 1.0
    train(config, tmp_path / "run")
    rows = list(csv.DictReader(open(tmp_path / "run" / "train_log.csv")))
    assert len(rows) == 4 and all(math.isfinite(float(r["pose_contrast_loss"])) for r in rows)
    assert sum(int(r["contrasted"]) for r in rows) >= 1  # an untrained network's maps pose wrong
    with pytest.raises(DatasetError, match="pose_contrast_temperature") as err:
        config_from_dict({"optim": {"pose_contrast_temperature": 0.0}, "data": {"train": [{"path": str(tmp_path)}]}},
                         tmp_path / "bad.toml")
    assert "bad.toml" in str(err.value)
