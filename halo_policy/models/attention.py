"""Attention from the current step's tokens into the memory: interchangeable, selected by name.

Every variant takes queries (B, H, Lq, d) and keys/values over [memory entries ; own tokens]
(B, H, Lk, d) with a boolean `memory_mask` (B or 1, Lq, Lk_mem) saying which memory entries each
query may see (its past only) and `own_mask` (1, Lq, Lk_own) for the step's own tokens, which
are always attended densely. Variants differ only in how they weigh the memory:

- `full`: softmax over every visible entry (the paper's Standard Transformer).
- `topk`: cosine similarity, hard top-k in the forward pass, straight-through gradient: the
  backward pass is that of the dense softmax, so entries outside the k still learn (HALO).
- `none`: the memory is ignored (the reactive control).

Sparse alternatives to top-k at the same budget of k entries (the paper's Table III), each a
dense softmax over the entries it selects and the step's own tokens:

- `window`: the k most recent visible entries.
- `strided`: k entries evenly spaced over the visible memory.
- `hierarchical`: entries grouped into segments of `SEGMENT` consecutive entries; a query scores
  each segment by the mean of its logits over the segment's visible entries, keeps the best
  max(1, k // SEGMENT) segments and attends to their entries.
- `gated`: every visible entry, each weighed by a learned sigmoid gate of its key (gated attention:
  the gate can shut entries out softly instead of selecting k).
- `pooled`: Scene Memory Transformer-like: one learned query per head pools the whole visible
  memory into one vector, the same for every step token.
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import nn

NEG = -1e9  # masked logit; finite so fully masked rows stay NaN-free
ROTARY_BASE = 10_000.0


def rotate(x: torch.Tensor, steps: torch.Tensor | None) -> torch.Tensor:
    """Rotary time codes (RoFormer's rotation, over control steps): x (B, H, L, dh) rotated by
    `steps` (B, L) or (L,), so that a query's dot product with a key depends on how far apart their
    steps are, never on the steps themselves. None leaves x as it is."""
    if steps is None:
        return x
    half = x.shape[-1] // 2
    inv_freq = ROTARY_BASE ** (-torch.arange(half, device=x.device, dtype=torch.float32) / half)
    angles = steps.to(torch.float32)[..., None] * inv_freq  # (B, L, half) or (L, half)
    if angles.dim() == 3:
        angles = angles[:, None]  # (B, 1, L, half): the same for every head
    cos, sin = angles.cos().to(x.dtype), angles.sin().to(x.dtype)
    x1, x2 = x[..., :half], x[..., half:]
    return torch.cat([x1 * cos - x2 * sin, x1 * sin + x2 * cos], dim=-1)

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
    # whether keys and queries take rotary time codes (`rotate`) when steps are given: not where a
    # learned query or a scan reads the keys, since there the rotation would tell absolute time
    rotary = True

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

    def memory_kv(self, mem: torch.Tensor, steps: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor]:
        """Keys and values of memory entries (B, N, D) -> 2 x (B, H, N, dh); cacheable per entry.
        `steps` (B, N): the entries' control steps, for rotary time codes."""
        k, v = self.kv(mem).chunk(2, dim=-1)
        return rotate(self.split(k), steps if self.rotary else None), self.split(v)

    def forward(self, x, own_mask, mem_k=None, mem_v=None, memory_mask=None, steps=None):
        """x: (B, Lq, D) the step tokens; own_mask: (Lq, Lq) bool; mem_k/v: (B, H, N, dh); `steps`
        (B, Lq) the tokens' control steps for rotary time codes (None: none)."""
        B, Lq, D = x.shape
        q = rotate(self.split(self.q(x)), steps if self.rotary else None)
        k_own, v_own = self.memory_kv(x, steps)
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


class _SelectedDense(MemoryAttention):
    """Dense softmax over a subset of the visible entries chosen by `select` (and own tokens)."""

    def select(self, q, mem_k, visible):  # visible (B, 1, Lq, N) -> selected (B, 1 or H, Lq, N)
        raise NotImplementedError

    def attend(self, q, k_own, v_own, own_mask, mem_k, mem_v, memory_mask):
        B = q.shape[0]
        visible = memory_mask.expand(B, -1, -1)[:, None]
        selected = self.select(q, mem_k, visible) & visible
        selected = selected.expand(B, self.h, -1, -1)
        mask = torch.cat([selected, own_mask.expand(B, self.h, -1, -1)], dim=-1)
        return self._dense(q, torch.cat([mem_k, k_own], dim=2), torch.cat([mem_v, v_own], dim=2), mask)


@register_attention("window")
class WindowAttention(_SelectedDense):
    """The k most recent visible entries."""

    def select(self, q, mem_k, visible):
        from_end = visible.flip(-1).cumsum(-1).flip(-1)  # 1 for the newest visible entry
        return from_end <= self.k


@register_attention("strided")
class StridedAttention(_SelectedDense):
    """min(k, n) entries evenly spaced over the n visible ones (always the oldest among them)."""

    def select(self, q, mem_k, visible):
        rank = visible.cumsum(-1) - 1  # 0-based position among the visible entries
        n = visible.sum(-1, keepdim=True).clamp_min(1)
        k = min(self.k, visible.shape[-1])
        # the entry where floor(rank * k / n) steps up: exactly min(k, n) of them
        return torch.div(rank * k, n, rounding_mode="floor") != torch.div((rank - 1) * k, n, rounding_mode="floor")


SEGMENT = 4  # entries per segment of the hierarchical attention


@register_attention("hierarchical")
class HierarchicalAttention(_SelectedDense):
    """Coarse-to-fine: choose segments by their mean logit, then attend to their entries."""

    def select(self, q, mem_k, visible):
        B, H, Lq, N = q.shape[0], self.h, q.shape[2], mem_k.shape[2]
        logits = torch.einsum("bhqd,bhkd->bhqk", q, mem_k) / math.sqrt(self.dh)
        segment = torch.arange(N, device=q.device) // SEGMENT
        n_seg = int(segment[-1]) + 1
        vis = visible.expand(B, H, Lq, N).float()
        sums = torch.zeros(B, H, Lq, n_seg, device=q.device).index_add_(-1, segment, logits * vis)
        counts = torch.zeros(B, H, Lq, n_seg, device=q.device).index_add_(-1, segment, vis)
        score = (sums / counts.clamp_min(1)).masked_fill(counts == 0, NEG)
        m = min(max(1, self.k // SEGMENT), n_seg)
        top = score.topk(m, dim=-1).indices
        keep = torch.zeros_like(score, dtype=torch.bool).scatter_(-1, top, True) & (counts > 0)
        return keep.gather(-1, segment.expand(B, H, Lq, N))


@register_attention("gated")
class GatedAttention(MemoryAttention):
    """Dense attention whose memory logits are shifted by log sigmoid(gate(key)) per head."""

    def __init__(self, d_model: int, n_heads: int, k: int = 8, dropout: float = 0.0):
        super().__init__(d_model, n_heads, k, dropout)
        self.gate = nn.Linear(self.dh, 1)

    def attend(self, q, k_own, v_own, own_mask, mem_k, mem_v, memory_mask):
        B = q.shape[0]
        mem_logits = torch.einsum("bhqd,bhkd->bhqk", q, mem_k) / math.sqrt(self.dh)
        mem_logits = mem_logits + F.logsigmoid(self.gate(mem_k)).transpose(-1, -2)  # (B, H, 1, N)
        mem_logits = mem_logits.masked_fill(~memory_mask.expand(B, -1, -1)[:, None], NEG)
        own_logits = (torch.einsum("bhqd,bhkd->bhqk", q, k_own) / math.sqrt(self.dh)).masked_fill(~own_mask, NEG)
        weights = torch.cat([mem_logits, own_logits], dim=-1).softmax(dim=-1)
        return weights @ torch.cat([mem_v, v_own], dim=2)


@register_attention("pooled")
class PooledAttention(MemoryAttention):
    """One learned query per head pools the visible memory; every step token receives that summary
    (beside dense attention over its own tokens)."""

    rotary = False  # its learned query would read absolute time off rotated keys

    def __init__(self, d_model: int, n_heads: int, k: int = 8, dropout: float = 0.0):
        super().__init__(d_model, n_heads, k, dropout)
        self.pool_query = nn.Parameter(torch.randn(n_heads, 1, self.dh) * 0.02)
        self.mix = nn.Parameter(torch.zeros(n_heads, 1, 1))  # how much of the summary enters, learned

    def attend(self, q, k_own, v_own, own_mask, mem_k, mem_v, memory_mask):
        B = q.shape[0]
        logits = torch.einsum("hqd,bhkd->bhqk", self.pool_query, mem_k) / math.sqrt(self.dh)  # (B, H, 1, N)
        visible = memory_mask.expand(B, -1, -1)[:, None]  # (B, 1, Lq, N)
        weights = logits.expand(-1, -1, q.shape[2], -1).masked_fill(~visible, NEG).softmax(dim=-1)
        summary = (weights @ mem_v) * visible.any(-1, keepdim=True)  # (B, H, Lq, dh); 0 with no memory
        return self.attend_own(q, k_own, v_own, own_mask) + self.mix.tanh() * summary
