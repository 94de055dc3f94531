"""The query cells' self-attention over pooled keys: each cell attends to the mean key and value of every
pool x pool block of cells, weighted by how many cells the block holds, instead of to every cell.

Why: at 640x480 the query side is 4,800 cells and pruning keeps most of them, so its self-attention is the
largest single cost of `match` (about 0.28 s of a 1 s pair; the cross-attention 0.24 s, the keypoints' own 0.05 s).
Pooling the keys by 2 x 2 divides that product by 4. Every cell keeps its own query, state and map, so the
maps stay dense; what is lost is the detail of which of four neighbouring cells a cell attends to.
Keys are pooled after the rotary encoding, so a block's key carries its cells' mean position.
"""

from __future__ import annotations

import math

import torch
from torch import nn
import torch.nn.functional as F
from kornia.feature.lightglue import apply_cached_rotary_emb


def pooled_self_block(block: nn.Module, x: torch.Tensor, encoding: torch.Tensor, cells: torch.Tensor,
                      grid_width: int, pool: int) -> torch.Tensor:
    """LightGlue's self-attention block ``block`` over tokens x (B, M, d) with their rotary encoding, the tokens
    being the cells ``cells`` (M,) (row-major indices into a grid ``grid_width`` wide), each attending to the
    pooled keys and values of the pool x pool blocks of those cells -> the tokens' new states (B, M, d)."""
    qkv = block.Wqkv(x).unflatten(-1, (block.num_heads, -1, 3)).transpose(1, 2)
    q = apply_cached_rotary_emb(encoding, qkv[..., 0])
    k = apply_cached_rotary_emb(encoding, qkv[..., 1])
    v = qkv[..., 2]
    rows, cols = cells // grid_width, cells % grid_width
    block_ids = (rows // pool) * -(-grid_width // pool) + cols // pool
    _, member, counts = torch.unique(block_ids, return_inverse=True, return_counts=True)
    batch, heads, _, dim = k.shape
    shape = (batch, heads, len(counts), dim)
    mean_k = k.new_zeros(shape).index_add_(2, member, k) / counts[:, None].to(k.dtype)
    mean_v = v.new_zeros(shape).index_add_(2, member, v) / counts[:, None].to(v.dtype)
    # a block of n cells stands for n keys: + ln n on its logit, carried by one more dimension of q and k
    ones = q.new_ones(batch, heads, q.shape[2], 1)
    log_counts = (counts.to(k.dtype).log() * math.sqrt(dim)).expand(batch, heads, -1)[..., None]
    context = F.scaled_dot_product_attention(torch.cat([q, ones], -1).contiguous(),
                                             torch.cat([mean_k, log_counts], -1).contiguous(),
                                             mean_v.contiguous(), scale=dim ** -0.5)
    message = block.out_proj(context.transpose(1, 2).flatten(start_dim=-2))
    return x + block.ffn(torch.cat([x, message], -1))


def layer_with_pooled_cells(layer: nn.Module, x0: torch.Tensor, x1: torch.Tensor, e0: torch.Tensor, e1: torch.Tensor,
                            cells: torch.Tensor, grid_width: int, pool: int) -> tuple[torch.Tensor, torch.Tensor]:
    """One LightGlue transformer layer (keypoints x0, query cells x1) with the cells' self-attention pooled."""
    x0 = layer.self_attn(x0, e0)
    x1 = pooled_self_block(layer.self_attn, x1, e1, cells, grid_width, pool)
    return layer.cross_attn(x0, x1)
