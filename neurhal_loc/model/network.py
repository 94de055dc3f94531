"""What every registered architecture (model/__init__.py ARCHITECTURES) is: a network from a reference image, its
keypoints and a query image to each keypoint's log-probability map over the query's padded plane (the paper's
Omega), and the loss it is trained with. The stages see only this interface."""

from __future__ import annotations

from dataclasses import asdict
from typing import TYPE_CHECKING, ClassVar

import torch
from torch import nn
import torch.nn.functional as F

from .loss import nre_loss, visibility_loss, visibility_targets
from .plane import MapPlane

if TYPE_CHECKING:
    from ..train.config import OptimConfig


class MapNetwork(nn.Module):
    """A registered architecture. Subclasses set ``name``, ``Conf`` (a frozen dataclass: every field a checkpoint
    stores), ``losses`` (the OptimConfig weights their ``loss`` reads), ``addable`` (conf fields that add
    parameters a fine-tune may start without: field -> parameter name prefixes) and implement
    ``maps_and_visibility`` and ``parameter_counts``; ``weightless`` names the conf fields a fine-tune may change
    over its starting checkpoint without any weight changing (gamma sizes the plane, not a weight: the
    ablation of outpainting fine-tunes a gamma = 0.5 file at gamma = 0)."""

    name: ClassVar[str] = ""
    Conf: ClassVar[type]
    losses: ClassVar[tuple[str, ...]] = ("nre_loss", "pose_contrast_loss")
    addable: ClassVar[dict[str, tuple[str, ...]]] = {}
    weightless: ClassVar[tuple[str, ...]] = ("gamma",)
    # single scalars that set how much of a term the maps take: they learn optim.nn_scale_lr_factor times faster
    fast_scalars: ClassVar[tuple[str, ...]] = ()

    def __init__(self, config):
        super().__init__()
        self.config = config

    def conf_dict(self) -> dict:
        return asdict(self.config)

    def plane(self, target_size: tuple[int, int]) -> MapPlane:
        return MapPlane.for_image(target_size, self.config.stride, self.config.gamma)

    def trunk_features(self, images: torch.Tensor) -> torch.Tensor:
        # A channels-last input makes oneDNN run the whole trunk channels-last, 2x (float32) to 4x
        # (bfloat16) faster on CPU; the attention layers want the default layout back.
        return self.trunk(images.contiguous(memory_format=torch.channels_last))

    def pair_trunk_features(self, source: torch.Tensor, target: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """The trunk's features of both images, in one pass where their sizes agree."""
        if source.shape[-2:] == target.shape[-2:]:
            return self.trunk_features(torch.cat([source, target])).split(len(source))
        return self.trunk_features(source), self.trunk_features(target)

    def forward(self, source: torch.Tensor, target: torch.Tensor, keypoints: torch.Tensor,
                keypoint_chunk: int | None = None) -> torch.Tensor:
        """source (B, 3, Hs, Ws), target (B, 3, Ht, Wt) RGB in [0, 1], keypoints (B, N, 2) source pixels
        -> log correspondence maps (B, N, Hp, Wp) over the padded plane of ``self.plane((Wt, Ht))``."""
        return self.maps_and_visibility(source, target, keypoints, keypoint_chunk)[0]

    def maps_and_visibility(self, source: torch.Tensor, target: torch.Tensor, keypoints: torch.Tensor,
                            keypoint_chunk: int | None = None, trunk: tuple[torch.Tensor, torch.Tensor] | None = None
                            ) -> tuple[torch.Tensor, torch.Tensor | None]:
        """The log maps of ``forward`` and each keypoint's visibility logit (B, N), float32, where the network has
        one (else None). ``trunk``: both images' trunk features, if already computed."""
        raise NotImplementedError

    def top_cells(self, source: torch.Tensor, target: torch.Tensor, keypoints: torch.Tensor, count: int,
                  keypoint_chunk: int | None = None, trunk: tuple[torch.Tensor, torch.Tensor] | None = None
                  ) -> tuple[torch.Tensor, torch.Tensor]:
        """Each keypoint's most likely cells of its ``forward`` log map, most likely first: flat indices into the
        padded plane (B, N, k) int64 and their log-probabilities (B, N, k) float32, k = min(count, the cells).
        What match stores; ``trunk`` as in maps_and_visibility."""
        maps = self.maps_and_visibility(source, target, keypoints, keypoint_chunk, trunk)[0].flatten(2)
        top = maps.topk(min(count, maps.shape[-1]), dim=-1)
        return top.indices, top.values

    def set_pruning(self, threshold: float) -> float:
        """At inference, let the tokens whose matchability falls below ``threshold`` (0 to 1; 0: none) leave the
        later attention layers, where the architecture can -> the threshold it now runs with (0 where it cannot)."""
        return 0.0

    def parameter_counts(self) -> dict[str, int]:
        """Parameters per block, and their total."""
        raise NotImplementedError

    def matching_features(self, trunk: torch.Tensor) -> torch.Tensor:
        """The features whose nearest neighbours ``nearest_neighbour_maps`` compares: the trunk's own."""
        return trunk

    @torch.no_grad()
    def nearest_neighbour_maps(self, source: torch.Tensor, target: torch.Tensor, keypoints: torch.Tensor) -> torch.Tensor:
        """Cosine similarity (B, N, Hp, Wp) of each keypoint's descriptor in ``matching_features`` to every target
        cell (-2 on the padding): the raw nearest-neighbour search the maps are measured against."""
        H_S = self.matching_features(self.trunk_features(source))
        H_T = self.matching_features(self.trunk_features(target))
        desc = sample_descriptors(H_S.contiguous(), keypoints, source.shape[-2:])
        pad = self.plane(target.shape[-1:-3:-1]).pad
        return cosine_plane(desc, F.normalize(H_T.float().flatten(2), dim=1), H_T.shape[-2:], pad, outside=-2.0)

    # Training: the loop calls configure_training once, then per batch predict (under autocast) and loss.
    def configure_training(self, optim: "OptimConfig") -> None:
        """What the losses asked for freezes or frees (nothing by default)."""

    def predict(self, batch: dict) -> dict:
        """What ``loss`` reads of a training batch: its log maps and visibility logits."""
        log_maps, visibility = self.maps_and_visibility(batch["source"], batch["target"], batch["keypoints"])
        return {"log_maps": log_maps, "visibility": visibility}

    def loss(self, prediction: dict, batch: dict, optim: "OptimConfig") -> tuple[torch.Tensor, dict]:
        """(the weighted sum of the losses ``optim`` switches on, float32; the training log's figures of the step):
        the paper's NRE loss (eq. 2) over every keypoint, the visibility's cross-entropy where it has one, and the
        pose contrast against the estimator's wrong poses."""
        log_maps, visibility = prediction["log_maps"], prediction["visibility"]
        loss, counts = nre_loss(log_maps, batch["cells"], batch["valid"])
        total = loss * optim.nre_loss
        row = {"loss": loss.item(), "used": counts["used"], "outside": counts["outside"]}
        if optim.visibility_loss and visibility is not None:
            targets = visibility_targets(optim.visibility_target, batch["labels"], log_maps, batch["cells"])
            vis = visibility_loss(visibility, targets, batch["valid"])
            total = total + optim.visibility_loss * vis
            row["visibility_loss"] = round(vis.item(), 4)
        if optim.pose_contrast_loss:
            from ..train.hard_negatives import hard_pose_contrast  # model/ reaches into train/ only where it trains

            plane = self.plane(batch["target"].shape[-1:-3:-1])
            contrast, figures = hard_pose_contrast(log_maps, batch, plane, optim.pose_contrast_temperature)
            total = total + optim.pose_contrast_loss * contrast
            row.update(figures)
        return total, row


def sample_descriptors(features: torch.Tensor, keypoints: torch.Tensor, image_hw: tuple[int, int]) -> torch.Tensor:
    """Bilinear samples (B, N, C) of a feature map (B, C, h, w) at source pixels (B, N, 2), pixel centres."""
    Hs, Ws = image_hw
    grid = torch.stack([(keypoints[..., 0] + 0.5) / Ws * 2 - 1, (keypoints[..., 1] + 0.5) / Hs * 2 - 1], -1)
    desc = F.grid_sample(features, grid[:, :, None].to(features.dtype), mode="bilinear", align_corners=False)
    return desc[..., 0].transpose(1, 2)


def cosine_plane(desc: torch.Tensor, target_unit: torch.Tensor, feature_hw: tuple[int, int], pad: tuple[int, int],
                 outside: float = 0.0) -> torch.Tensor:
    """cos(keypoint descriptors (B, N, C), unit target features (B, C, h*w)) over the padded plane
    (B, N, h + 2 pad_y, w + 2 pad_x), float32, ``outside`` on the padding."""
    cos = F.normalize(desc.float(), dim=-1) @ target_unit
    px, py = pad
    return F.pad(cos.view(*cos.shape[:2], *feature_hw), (px, px, py, py), value=outside)
