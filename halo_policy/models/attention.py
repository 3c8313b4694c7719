"""Attention from the current step's tokens into the memory: interchangeable, selected by name.

Every variant takes queries (B, H, Lq, d) and keys/values over [memory entries ; own tokens]
(B, H, Lk, d) with a boolean `memory_mask` (B or 1, Lq, Lk_mem) saying which memory entries each
query may see (its past only) and `own_mask` (1, Lq, Lk_own) for the step's own tokens, which
are always attended densely. Variants differ only in how they weigh the memory:

- `full`: softmax over every visible entry (the paper's Standard Transformer).
- `topk`: cosine similarity, hard top-k in the forward pass, straight-through gradient: the
  backward pass is that of the dense softmax, so entries outside the k still learn (HALO).
- `none`: the memory is ignored (the reactive control).
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import nn

NEG = -1e9  # masked logit; finite so fully masked rows stay NaN-free

_ATTENTION: dict[str, type] = {}


def register_attention(name: str):
    def wrap(cls):
        if name in _ATTENTION:
            raise ValueError(f"attention {name!r} is already registered")
        _ATTENTION[name] = cls
        cls.name = name
        return cls

    return wrap


def attention_names() -> list[str]:
    return list(_ATTENTION)


def build_attention(name: str, **kwargs) -> "MemoryAttention":
    if name not in _ATTENTION:
        raise ValueError(f"unknown retrieval attention {name!r}; choose one of {', '.join(_ATTENTION)}")
    return _ATTENTION[name](**kwargs)


class MemoryAttention(nn.Module):
    """Base: multi-head attention of a step's tokens over memory entries and its own tokens."""

    name = ""

    def __init__(self, d_model: int, n_heads: int, k: int = 8, dropout: float = 0.0):
        super().__init__()  # `dropout` applies to the output projection: weight dropout was slow on CPU
        if d_model % n_heads:
            raise ValueError(f"d_model {d_model} must be divisible by n_heads {n_heads}")
        self.h, self.dh, self.k = n_heads, d_model // n_heads, k
        self.q = nn.Linear(d_model, d_model)
        self.kv = nn.Linear(d_model, 2 * d_model)
        self.out = nn.Linear(d_model, d_model)
        self.dropout = dropout

    def split(self, x: torch.Tensor) -> torch.Tensor:
        B, L, D = x.shape
        return x.view(B, L, self.h, self.dh).transpose(1, 2)  # (B, H, L, dh)

    def memory_kv(self, mem: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Keys and values of memory entries (B, N, D) -> 2 x (B, H, N, dh); cacheable per entry."""
        k, v = self.kv(mem).chunk(2, dim=-1)
        return self.split(k), self.split(v)

    def forward(self, x, own_mask, mem_k=None, mem_v=None, memory_mask=None):
        """x: (B, Lq, D) the step tokens; own_mask: (Lq, Lq) bool; mem_k/v: (B, H, N, dh)."""
        B, Lq, D = x.shape
        q = self.split(self.q(x))
        k_own, v_own = self.memory_kv(x)
        if mem_k is None or mem_k.shape[2] == 0 or self.name == "none":
            y = self.attend_own(q, k_own, v_own, own_mask)
        else:
            y = self.attend(q, k_own, v_own, own_mask, mem_k, mem_v, memory_mask)
        y = y.transpose(1, 2).reshape(B, Lq, D)
        return F.dropout(self.out(y), self.dropout, self.training)

    def _dense(self, q, k, v, mask):
        return F.scaled_dot_product_attention(q, k, v, attn_mask=mask)

    def attend_own(self, q, k_own, v_own, own_mask):
        """Attention over the step's own tokens alone (an empty memory)."""
        return self._dense(q, k_own, v_own, own_mask)

    def attend(self, q, k_own, v_own, own_mask, mem_k, mem_v, memory_mask):
        raise NotImplementedError


@register_attention("none")
class NoMemoryAttention(MemoryAttention):
    """The step's own tokens only."""


@register_attention("full")
class FullAttention(MemoryAttention):
    """Dense softmax over all visible memory entries and the step's own tokens."""

    def attend(self, q, k_own, v_own, own_mask, mem_k, mem_v, memory_mask):
        k = torch.cat([mem_k, k_own], dim=2)
        v = torch.cat([mem_v, v_own], dim=2)
        mask = torch.cat([memory_mask.expand(q.shape[0], -1, -1), own_mask.expand(q.shape[0], -1, -1)], dim=-1)
        return self._dense(q, k, v, mask[:, None])


@register_attention("topk")
class TopKAttention(MemoryAttention):
    """Hard top-k over memory entries by cosine similarity, with a straight-through gradient.

    Forward: each head of each query keeps the k visible entries with the highest cosine
    similarity, and a softmax (over those k and the step's own tokens) of the scaled cosine
    logits weighs them. Backward: the gradient of the dense softmax over every visible entry,
    so an entry just outside the k is pushed up if it would have helped.
    """

    def __init__(self, d_model: int, n_heads: int, k: int = 8, dropout: float = 0.0):
        super().__init__(d_model, n_heads, k, dropout)
        # cosine logits live in [-1, 1]: a learned temperature per head makes the softmax sharp enough
        self.log_scale = nn.Parameter(torch.full((n_heads, 1, 1), math.log(10.0)))

    def logits(self, q, k):
        return torch.einsum("bhqd,bhkd->bhqk", F.normalize(q, dim=-1), F.normalize(k, dim=-1)) * self.log_scale.exp()

    def attend_own(self, q, k_own, v_own, own_mask):
        # the same cosine logits as with a memory, so an empty memory is just a memory with no entries
        weights = self.logits(q, k_own).masked_fill(~own_mask, NEG).softmax(dim=-1)
        return weights @ v_own

    def attend(self, q, k_own, v_own, own_mask, mem_k, mem_v, memory_mask):
        B = q.shape[0]
        mem_logits = self.logits(q, mem_k)  # (B, H, Lq, N)
        visible = memory_mask.expand(B, -1, -1)[:, None]  # (B, 1, Lq, N)
        mem_logits = mem_logits.masked_fill(~visible, NEG)
        own_logits = self.logits(q, k_own).masked_fill(~own_mask, NEG)
        k = min(self.k, mem_logits.shape[-1])
        top = mem_logits.topk(k, dim=-1).indices
        selected = torch.zeros_like(mem_logits, dtype=torch.bool).scatter_(-1, top, True) & visible
        hard_logits = torch.cat([mem_logits.masked_fill(~selected, NEG), own_logits], dim=-1)
        hard = hard_logits.softmax(dim=-1)
        if torch.is_grad_enabled() and (q.requires_grad or mem_k.requires_grad):
            soft = torch.cat([mem_logits, own_logits], dim=-1).softmax(dim=-1)
            weights = hard.detach() + soft - soft.detach()  # value of hard, gradient of soft
        else:
            weights = hard
        v = torch.cat([mem_v, v_own], dim=2)
        return weights @ v

    def selected_entries(self, q, mem_k, memory_mask) -> torch.Tensor:
        """Indices (B, H, Lq, k) of the entries each head picks: for the retrieval views."""
        mem_logits = self.logits(q, mem_k).masked_fill(~memory_mask.expand(q.shape[0], -1, -1)[:, None], NEG)
        return mem_logits.topk(min(self.k, mem_logits.shape[-1]), dim=-1).indices
