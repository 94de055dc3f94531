"""LightGlue's point pruning at inference: after each attention layer but the last, the tokens that layer's
pruning head scores below a threshold leave the remaining layers.

Why: attention costs the product of the two token counts, and at low overlap most reference keypoints and query
cells are out of view: they leave after two or three layers. A pruned keypoint's map is the uniform one inside
the image, at the visibility its last layer gave it; a pruned query cell takes no keypoint's visible mass.

Two kinds of heads: the wheel's own per-layer matchability (trained with LighterGlue's layers before this project
fine-tuned them; one head for both token sets), and heads fitted on the shipped layers (``FittedPruningHeads``, a
keypoint head and a cell head per layer, trained with ``optim.pruning_loss`` to say whether a token still carries
anything at the end: docs/model-history.md, "Fitted pruning heads").
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import nn
import torch.nn.functional as F

# A side is never pruned below this many tokens: attention over a handful of tokens is cheap, and an empty side
# would leave nothing to match.
MIN_KEPT = 64
# A token "carries something" at the end when it holds this much visible mass: a keypoint whose in-image map
# peaks at it, a query cell on which some keypoint puts it. Below it a map is within a few hundredths of the
# flat one a pruned token gets.
CARRIES_MASS = 0.1
# Positives are the few tokens that matter at low overlap: losing one costs more than keeping a useless one.
POSITIVE_WEIGHT = 4.0


class WheelPruningHeads:
    """The wheel's per-layer matchability heads (kornia MatchAssignment modules, not part of any checkpoint),
    one for both token sets."""

    def __init__(self, assignments: list[nn.Module]):
        self.assignments = assignments

    def logits(self, layer: int, x0: torch.Tensor, x1: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """States (B, N, d) and (B, M, d) after ``layer`` -> their matchability logits (B, N) and (B, M)."""
        head = self.assignments[layer]
        return head.matchability(x0)[..., 0], head.matchability(x1)[..., 0]

    def to(self, device) -> "WheelPruningHeads":
        self.assignments = [a.to(device) for a in self.assignments]
        return self


class FittedPruningHeads(nn.Module):
    """Per layer but the last, a keypoint head and a query-cell head (Linear d -> 1), started from the wheel's
    matchability of that layer and fitted on the file's own layers."""

    def __init__(self, assignments: list[nn.Module]):
        super().__init__()
        self.keypoints = nn.ModuleList(_copy_linear(a.matchability) for a in assignments)
        self.cells = nn.ModuleList(_copy_linear(a.matchability) for a in assignments)

    def logits(self, layer: int, x0: torch.Tensor, x1: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """States (B, N, d) and (B, M, d) after ``layer`` -> the logits that each token still carries something at
        the end, (B, N) and (B, M)."""
        return self.keypoints[layer](x0)[..., 0], self.cells[layer](x1)[..., 0]


def _copy_linear(linear: nn.Linear) -> nn.Linear:
    copy = nn.Linear(linear.in_features, linear.out_features)
    copy.load_state_dict(linear.state_dict())
    return copy


@dataclass
class Kept:
    """What survived the layers: the indices of the kept tokens (N0,) and (N1,) into the first and second sets,
    and for every token of the first set the pruning logit it had when it left (inf for those kept)."""

    first: torch.Tensor
    second: torch.Tensor
    first_left_at: torch.Tensor


def layers_with_pruning(layers: nn.ModuleList, heads: WheelPruningHeads | FittedPruningHeads, threshold: float,
                        x0: torch.Tensor, x1: torch.Tensor, e0: torch.Tensor, e1: torch.Tensor
                        ) -> tuple[torch.Tensor, torch.Tensor, Kept]:
    """LightGlue's layers over one pair's tokens x0 (1, N, d) and x1 (1, M, d) with their positional encodings
    e0 (2, 1, 1, N, d') and e1, pruning after layer i the tokens whose sigmoid of ``heads.logits(i, ...)`` is
    below ``threshold`` -> the kept tokens' last states and what was kept."""
    kept0 = torch.arange(x0.shape[1], device=x0.device)
    kept1 = torch.arange(x1.shape[1], device=x1.device)
    left_at = torch.full((x0.shape[1],), float("inf"), device=x0.device)
    logit = torch.logit(torch.tensor(threshold)).item()
    for i, layer in enumerate(layers):
        x0, x1 = layer(x0, x1, e0, e1)
        if i == len(layers) - 1:
            break
        z0, z1 = (z[0] for z in heads.logits(i, x0, x1))
        keep0, keep1 = z0 > logit, z1 > logit
        if int(keep0.sum()) >= MIN_KEPT:
            left_at[kept0[~keep0]] = z0[~keep0]
            kept0, x0, e0 = kept0[keep0], x0[:, keep0], e0[..., keep0, :]
        if int(keep1.sum()) >= MIN_KEPT:
            kept1, x1, e1 = kept1[keep1], x1[:, keep1], e1[..., keep1, :]
    return x0, x1, Kept(kept0, kept1, left_at)


def pruning_targets(in_image: torch.Tensor, visibility_logit: torch.Tensor, valid: torch.Tensor
                    ) -> tuple[torch.Tensor, torch.Tensor]:
    """The full layers' in-image log maps (B, N, M), visibility logits (B, N, 1) and valid keypoints (B, N) ->
    whether each keypoint (B, N) and each query cell (B, M) carries at least CARRIES_MASS of visible mass."""
    mass = torch.sigmoid(visibility_logit.float()) * in_image.float().exp() * valid[..., None]
    return (mass.amax(-1) >= CARRIES_MASS).float(), (mass.amax(-2) >= CARRIES_MASS).float()


def pruning_loss(heads: FittedPruningHeads, states: list[tuple[torch.Tensor, torch.Tensor]],
                 targets: tuple[torch.Tensor, torch.Tensor], valid: torch.Tensor) -> torch.Tensor:
    """The heads' binary cross-entropy against ``pruning_targets`` on the states after every layer but the last
    (detached: only the heads learn), the valid keypoints and every cell, averaged over layers and sides."""
    weight = torch.tensor(POSITIVE_WEIGHT, device=valid.device)
    total = torch.zeros((), device=valid.device)
    for layer, (x0, x1) in enumerate(states):
        z0, z1 = heads.logits(layer, x0.detach().float(), x1.detach().float())
        keypoint = F.binary_cross_entropy_with_logits(z0, targets[0], pos_weight=weight, reduction="none")
        total = total + (keypoint * valid).sum() / valid.sum().clamp(min=1)
        total = total + F.binary_cross_entropy_with_logits(z1, targets[1], pos_weight=weight)
    return total / (2 * len(states))
