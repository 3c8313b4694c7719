"""The policy's encoders: time codes, the learned pooling of a camera's frozen tokens, spatial-softmax
keypoints over the tokens, and the instruction or question encoder."""

from __future__ import annotations

import math

import torch
from torch import nn

def time_embedding(steps: torch.Tensor, d: int) -> torch.Tensor:
    """Sinusoidal embedding of control-step times (any shape) -> (..., d)."""
    half = d // 2
    freqs = torch.exp(-math.log(10_000.0) * torch.arange(half, device=steps.device) / half)
    angles = steps.float()[..., None] * freqs
    return torch.cat([angles.sin(), angles.cos()], dim=-1)


class AttentionPool(nn.Module):
    """Learned-query attention over a camera's backbone tokens -> one embedding."""

    def __init__(self, feature_dim: int, d: int, n_heads: int, num_queries: int, n_tokens: int = 0):
        super().__init__()
        self.proj = nn.Sequential(nn.LayerNorm(feature_dim), nn.Linear(feature_dim, d))
        self.queries = nn.Parameter(torch.randn(num_queries, d) * 0.02)
        # per query (camera) and token place; None: the pooling is blind to where a token lies
        self.positions = nn.Parameter(torch.randn(num_queries, n_tokens, d) * 0.02) if n_tokens else None
        self.attn = nn.MultiheadAttention(d, n_heads, batch_first=True)

    def forward(self, tokens: torch.Tensor, which: int) -> torch.Tensor:
        lead, (n, c) = tokens.shape[:-2], tokens.shape[-2:]
        x = self.proj(tokens.reshape(-1, n, c))  # (M, n, d)
        if self.positions is not None:
            x = x + self.positions[which]
        q = self.queries[which].expand(x.shape[0], 1, -1)
        y, _ = self.attn(q, x, x, need_weights=False)
        return y.reshape(*lead, -1)


class TextEncoder(nn.Module):
    """Instruction (or question) token ids (B, L) -> one token (B, 1, d): hashed embeddings,
    positions, learned-query pooling."""

    def __init__(self, buckets: int, max_tokens: int, d: int, n_heads: int):
        super().__init__()
        self.buckets = buckets
        self.embed = nn.Embedding(buckets, d)
        # positions on the scale of the token embeddings (N(0, 1)): started 50 times smaller, the pooled
        # question was a bag of words, and "the burner left of the button?" read as its mirror
        self.pos = nn.Parameter(torch.randn(max_tokens, d))
        self.query = nn.Parameter(torch.randn(1, 1, d) * 0.02)
        self.attn = nn.MultiheadAttention(d, n_heads, batch_first=True)

    def forward(self, ids: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
        B, L = ids.shape
        x = self.embed(ids % self.buckets) + self.pos[:L]
        y, _ = self.attn(self.query.expand(B, -1, -1), x, x, key_padding_mask=~mask, need_weights=False)
        return y


def square_grid_side(n_tokens: int) -> int | None:
    """The side of a square token grid of `n_tokens`, or None when they do not form one."""
    side = math.isqrt(n_tokens)
    return side if side * side == n_tokens else None


class SpatialKeypoints(nn.Module):
    """Per camera: `keypoints` learned score maps over a square token grid, each reduced to its
    softmax-expected (x, y) in [-1, 1], projected to one embedding (added to the pooled one)."""

    def __init__(self, feature_dim: int, d: int, n_tokens: int, num_cameras: int, keypoints: int):
        super().__init__()
        side = square_grid_side(n_tokens)
        if side is None:
            raise ValueError(f"PolicyConfig.keypoints needs a square token grid, got {n_tokens} tokens; "
                             "set keypoints=0 for this backbone")
        ys, xs = torch.meshgrid(torch.linspace(-1, 1, side), torch.linspace(-1, 1, side), indexing="ij")
        self.register_buffer("grid", torch.stack([xs.flatten(), ys.flatten()], -1), persistent=False)  # (n, 2)
        self.score = nn.ModuleList(nn.Sequential(nn.LayerNorm(feature_dim), nn.Linear(feature_dim, keypoints))
                                   for _ in range(num_cameras))
        self.out = nn.ModuleList(nn.Linear(2 * keypoints, d) for _ in range(num_cameras))

    def forward(self, tokens: torch.Tensor, which: int) -> torch.Tensor:
        attn = self.score[which](tokens).softmax(dim=-2)  # (..., n, K)
        coords = torch.einsum("...nk,nc->...kc", attn, self.grid)  # (..., K, 2)
        return self.out[which](coords.flatten(-2))
