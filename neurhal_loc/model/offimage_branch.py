"""Learned hallucination for the xfeat-lighterglue network (its conf's outpaint_layers): each reference keypoint's
distribution over the whole padded plane Omega of the paper, its off-image cells included.

The cells of the plane outside the query image become tokens: a learned vector lambda at each, its position
(outside the image) given to attention as LightGlue's rotary encoding. They read what the matcher found,
through attention layers initialised from LighterGlue's last ones and trained:
  - self-attention from the off-image tokens to the query image's tokens (the matcher's last states), each
    query at its own out-of-image position, so what a token gathers depends on where it lies from each cell;
  - cross-attention from the off-image tokens to the reference keypoints' last states.
The matcher itself is untouched (its tokens never attend to the new ones): the identified keypoints' in-image
maps are those of the weights it starts from.

A keypoint's hallucination map is a softmax over every plane cell: on the off-image cells, the branch's
tokens' codes scored against the keypoint's code; on the image's cells one logit per keypoint, from its state
(how much of its hidden mass lies in view). Both start at 0, so a fine-tune starts from the uniform map the
branch replaces. NeurHal mixes v * in-image map + (1 - v) * hallucination map, v the keypoint's visibility.

Why the image's cells get no codes of their own: with the matcher's states as codes there (tried first,
HoloLens validation half, 200 steps), the branch became a second, worse matcher for the keypoints in view
(identified NRE 4.96 -> 5.03, argmax error 39 -> 72 px) while it learned to outpaint; placing hidden keypoints
in view (inpainting) is left to the matcher's map. Why one logit per keypoint: with one for all, the branch
moved the hidden mass of keypoints in view off the image too (step 100: identified NRE 4.96 -> 5.04).
"""

from __future__ import annotations

import copy
import math
from dataclasses import dataclass

import torch
from torch import nn
import torch.nn.functional as F


@dataclass
class Hallucination:
    """What the hallucination maps of a pair batch are made of: keypoint codes (B, N, d), off-image cell codes
    (B, m, d), the plane's in-image mask (cells,) and each keypoint's logit of the in-image cells (B, N, 1);
    their log maps are made chunk by chunk (log_maps)."""

    keypoint_codes: torch.Tensor
    offimage_codes: torch.Tensor
    inside: torch.Tensor
    in_image_logit: torch.Tensor
    share: float = 1.0  # of the learned map in the hallucination, the rest uniform (XFeatLighterGlueConfig)

    def log_maps(self, start: int, stop: int) -> torch.Tensor:
        """Log-probabilities over the plane (B, stop - start, cells) of keypoints start..stop, float32."""
        codes = self.keypoint_codes[:, start:stop]
        logits = self.in_image_logit[:, start:stop].float().expand(-1, -1, self.inside.numel()).clone()
        with torch.autocast(codes.device.type, enabled=False):  # under bfloat16 autocast the product would be bf16
            logits[..., ~self.inside] = codes.float() @ self.offimage_codes.float().transpose(1, 2)
        learned = logits.log_softmax(-1)
        if self.share >= 1.0:
            return learned
        uniform = torch.full_like(learned, -math.log(self.inside.numel()))
        if self.share <= 0.0:
            return uniform
        return torch.logaddexp(learned + math.log(self.share), uniform + math.log1p(-self.share))


class OffImageBranch(nn.Module):
    """Off-image tokens and the layers that place hidden keypoints (module docstring)."""

    def __init__(self, layers: nn.ModuleList, final_proj: nn.Linear, input_proj: nn.Linear, layer_count: int):
        super().__init__()
        dim = final_proj.in_features
        # copies of the matcher's last layers: a start that already reads its tokens, trained apart from them
        picked = [copy.deepcopy(layer) for layer in list(layers)[-layer_count:]]
        self.self_blocks = nn.ModuleList(layer.self_attn for layer in picked)
        self.cross_blocks = nn.ModuleList(layer.cross_attn for layer in picked)
        self.token = nn.Parameter(input_proj.bias.detach().clone())  # lambda: what a zero descriptor projects to
        self.keypoint_proj = nn.Linear(dim, dim)
        nn.init.zeros_(self.keypoint_proj.weight)  # every logit 0: a fine-tune starts from the uniform map
        nn.init.zeros_(self.keypoint_proj.bias)
        self.cell_proj = copy.deepcopy(final_proj)
        self.log_scale = nn.Parameter(torch.zeros(()))
        self.in_image_head = nn.Linear(dim, 1)
        nn.init.zeros_(self.in_image_head.weight)
        nn.init.zeros_(self.in_image_head.bias)
        for p in self.parameters():
            p.requires_grad_(True)  # the matcher's layers it copies may be frozen

    def forward(self, x0: torch.Tensor, x1: torch.Tensor, encoding1: torch.Tensor, off_encoding: torch.Tensor,
                inside: torch.Tensor) -> Hallucination:
        """The matcher's last keypoint states x0 (B, N, d) and query-cell states x1 (B, n, d), the rotary
        encodings of the query cells and of the off-image cells (2, B|1, 1, n|m, d), and the plane's in-image
        mask (cells,) bool, row-major (n True, m False) -> the Hallucination of the pair batch (at gamma = 0,
        with no off-image cell, the uniform map over the image)."""
        B, m = x1.shape[0], int((~inside).sum())
        y = self.token.expand(B, m, -1)
        if m:
            for self_block, cross_block in zip(self.self_blocks, self.cross_blocks):
                y = _attend_to_image(self_block, y, off_encoding, x1, encoding1)
                y = _attend_to_keypoints(cross_block, y, x0)
        scale = self.log_scale.exp() / math.sqrt(x0.shape[-1])
        return Hallucination(self.keypoint_proj(x0) * scale, self.cell_proj(y), inside, self.in_image_head(x0))


def _rotary(encoding: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
    """LightGlue's rotary position encoding of queries or keys t (B, heads, n, d)."""
    pairs = t.unflatten(-1, (-1, 2))
    half_turned = torch.stack((-pairs[..., 1], pairs[..., 0]), -1).flatten(-2)
    return t * encoding[0] + half_turned * encoding[1]


def _attend_to_image(block: nn.Module, y: torch.Tensor, encoding_y: torch.Tensor, x: torch.Tensor,
                     encoding_x: torch.Tensor) -> torch.Tensor:
    """A LightGlue self-attention block whose queries are the off-image tokens y and whose keys and values
    are the image's tokens x, each rotary-encoded at its own position."""
    heads = block.num_heads

    def qkv(t):
        return block.Wqkv(t).unflatten(-1, (heads, -1, 3)).transpose(1, 2).unbind(-1)

    q, _, _ = qkv(y)
    _, k, v = qkv(x)
    context = F.scaled_dot_product_attention(_rotary(encoding_y, q), _rotary(encoding_x, k), v)
    message = block.out_proj(context.transpose(1, 2).flatten(-2))
    return y + block.ffn(torch.cat([y, message], -1))


def _attend_to_keypoints(block: nn.Module, y: torch.Tensor, x0: torch.Tensor) -> torch.Tensor:
    """A LightGlue cross-attention block, one way: the off-image tokens y read the reference keypoints x0."""
    split = lambda t: t.unflatten(-1, (block.heads, -1)).transpose(1, 2)  # noqa: E731
    context = F.scaled_dot_product_attention(split(block.to_qk(y)), split(block.to_qk(x0)), split(block.to_v(x0)))
    message = block.to_out(context.transpose(1, 2).flatten(-2))
    return y + block.ffn(torch.cat([y, message], -1))
