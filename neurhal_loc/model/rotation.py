"""Which quarter turn of the query image faces the reference most nearly upright (match's rotation search).

Neither XFeat's features nor LighterGlue's layers are rotation invariant: on TUM fr1/rpy (a handheld camera
rolled on purpose) NeurHal+NRE poses 91% of the pairs whose relative roll is under 45 degrees and 21% of those
over 60 (XFeat 96% and 17%; SIFT, rotation invariant, 83% and 83%). Turning the query by the quarter turn
that undoes most of the roll brings such a pair back under 45 degrees. The turn is chosen from the trunk's
1/8 features alone (cheap next to the head): the count of confident mutual nearest neighbours between the
reference's cells and each turned query's cells peaks at the turn nearest upright.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F

# A mutual nearest neighbour counts when its cosine is above this: XFeat's 1/8 features of matching cells
# lie around 0.9, while at a wrong turn most mutual pairs are chance ones, under 0.8.
CONFIDENT_COSINE = 0.8
# A turn is taken only when it has this many times the untouched query's count: near 45 degrees of roll
# two turns score alike, and a scene without roll must never pay for a chance lead.
TURN_MARGIN = 1.25


def quarter_turn_scores(model, source: torch.Tensor, target: torch.Tensor) -> list[int]:
    """For k = 0..3: how many of the source's 1/8 cells have a confident mutual nearest neighbour among the
    cells of the target turned k quarter turns counter-clockwise (torch.rot90). ``source`` and ``target`` are
    (1, 3, H, W) RGB in [0, 1]."""
    def unit_cells(image: torch.Tensor) -> torch.Tensor:
        features = model.trunk_features(image)[0].float()
        return F.normalize(features.flatten(1), dim=0)  # (C, cells)

    reference = unit_cells(source)
    scores = []
    for k in range(4):
        cos = reference.T @ unit_cells(torch.rot90(target, k, dims=(-2, -1)))
        best, forward = cos.max(1)
        mutual = cos.argmax(0)[forward] == torch.arange(len(forward), device=cos.device)
        scores.append(int((mutual & (best > CONFIDENT_COSINE)).sum()))
    return scores


def upright_quarter_turns(scores: list[int]) -> int:
    """The quarter turn (0..3) to apply to the query: the best-scoring one if it beats the untouched query's
    score by TURN_MARGIN, else 0."""
    best = max(range(4), key=lambda k: scores[k])
    return best if scores[best] > TURN_MARGIN * scores[0] else 0
