"""Gated multi-head attention of NeurHal: softmax(g * QK^T / sqrt(d)) V with g = sigmoid(max QK^T / sqrt(d)).

Keys and values are max-pooled with stride 2 over their 2D map. The gate is per query (the max
over keys of its scaled logits). Since softmax(g_i s_ij) = softmax over j of (g_i q_i) . k_j, the
gate scales the query, and torch's scaled_dot_product_attention does the rest without a dense
queries x keys matrix; the max is taken in chunks of queries for the same reason.
"""

from __future__ import annotations

import math

import torch
from torch import nn
import torch.nn.functional as F

# Queries per chunk when computing the gate's max: small enough that a chunk's logits stay in the
# CPU's caches (2x faster in bfloat16, 1.15x in float32, than chunks of 4,096 on the 19,200 queries
# of a 640x480 target).
GATE_CHUNK = 128


def gated_attention(q: torch.Tensor, k: torch.Tensor, v: torch.Tensor, chunk: int = GATE_CHUNK) -> torch.Tensor:
    """q (B, h, N, d), k and v (B, h, M, d) -> (B, h, N, d)."""
    scale = 1.0 / math.sqrt(q.shape[-1])
    maxima = torch.cat(
        [(q[:, :, i : i + chunk] @ k.transpose(-1, -2)).amax(dim=-1, keepdim=True) for i in range(0, q.shape[2], chunk)],
        dim=2,
    )
    gate = torch.sigmoid(maxima * scale)
    return F.scaled_dot_product_attention(q * gate, k, v, scale=scale)


def pooled_tokens(memory: torch.Tensor, pool: int) -> torch.Tensor:
    """A 2D map (B, C, H, W), max-pooled with stride ``pool``, as tokens (B, M, C)."""
    if pool > 1:
        memory = F.max_pool2d(memory, pool, stride=pool, ceil_mode=True)
    return memory.flatten(2).transpose(1, 2)


class GatedAttentionLayer(nn.Module):
    """Tokens x (B, N, C) attend to a 2D map (B, C, H, W); residual update through an MLP on [x, message]."""

    def __init__(self, dim: int, heads: int = 4, pool: int = 2):
        super().__init__()
        if dim % heads:
            raise ValueError(f"dim {dim} is not divisible by {heads} heads")
        self.heads, self.pool = heads, pool
        self.q = nn.Linear(dim, dim)
        self.k = nn.Linear(dim, dim)
        self.v = nn.Linear(dim, dim)
        self.merge = nn.Linear(dim, dim)
        self.mlp = nn.Sequential(nn.Linear(2 * dim, 2 * dim), nn.LayerNorm(2 * dim), nn.ReLU(inplace=True), nn.Linear(2 * dim, dim))
        nn.init.zeros_(self.mlp[-1].bias)

    def _split(self, x: torch.Tensor) -> torch.Tensor:
        B, N, C = x.shape
        return x.view(B, N, self.heads, C // self.heads).transpose(1, 2)

    def forward(self, x: torch.Tensor, memory: torch.Tensor) -> torch.Tensor:
        return self.attend(x, pooled_tokens(memory, self.pool))

    def attend(self, x: torch.Tensor, mem: torch.Tensor) -> torch.Tensor:
        """``forward`` on memory tokens already pooled (B, M, C): layers attending to one map pool it once."""
        out = gated_attention(self._split(self.q(x)), self._split(self.k(mem)), self._split(self.v(mem)))
        message = self.merge(out.transpose(1, 2).reshape(x.shape))
        return x + self.mlp(torch.cat([x, message], dim=-1))
