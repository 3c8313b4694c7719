"""The policy backbone f: local-attention layers, then retrieval layers over the whole memory.

Two streams of tokens:

- memory entries (B, N, D), three per memory stride (one per camera, one for the actions), in time
  order. Local layers let each entry attend to the `window` entries before it (causal): that is all
  an entry ever sees, so its representations can be computed once, when it is written, and cached.
- the query step's own tokens (B, Q, T, D) for Q query strides (instruction, one per camera, a
  readout). In local layers they attend to their own T tokens and the last `window` entries before
  their stride; in retrieval layers to their own tokens and, through the chosen attention
  variant (`topk`, `full`, `none`), to every entry before their stride.

`forward` runs both streams in parallel over whole episodes (training); `StreamingState` plus
`append_entries` / `query` do the same step by step (closed loop), with equal results.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import torch
import torch.nn.functional as F
from torch import nn

from halo_policy.models.attention import build_attention, rotate


class MLP(nn.Sequential):
    def __init__(self, d: int, hidden: int, dropout: float = 0.0):
        super().__init__(nn.Linear(d, hidden), nn.GELU(), nn.Dropout(dropout), nn.Linear(hidden, d))


class LocalLayer(nn.Module):
    """Pre-norm block: windowed causal attention over entries; step tokens look at the recent ones."""

    def __init__(self, d: int, n_heads: int, window: int, dropout: float):
        super().__init__()
        self.h, self.dh, self.window = n_heads, d // n_heads, window
        self.norm1, self.norm2 = nn.LayerNorm(d), nn.LayerNorm(d)
        self.qkv = nn.Linear(d, 3 * d)
        self.out = nn.Linear(d, d)
        self.mlp = MLP(d, 4 * d, dropout)

    def _heads(self, x):  # (B, L, D) -> (B, H, L, dh)
        B, L, _ = x.shape
        return x.view(B, L, self.h, self.dh).transpose(1, 2)

    def qkv_of(self, x, steps=None):
        """Queries, keys, values (B, H, L, dh) of x (B, L, D); `steps` (B, L): rotary time codes."""
        q, k, v = self.qkv(self.norm1(x)).chunk(3, dim=-1)
        return rotate(self._heads(q), steps), rotate(self._heads(k), steps), self._heads(v)

    def _attend(self, x, q, k, v, mask):
        B, L, D = x.shape
        # no dropout on attention weights: on CPU it forces the slow path and cost a third of a step
        y = F.scaled_dot_product_attention(q, k, v, attn_mask=mask)
        x = x + self.out(y.transpose(1, 2).reshape(B, L, D))
        return x + self.mlp(self.norm2(x))

    def entries(self, x, past_k=None, past_v=None, steps=None):
        """New entries x (B, n, D) after `past` cached ones (B, H, P, dh): returns (x, k, v)."""
        q, k, v = self.qkv_of(x, steps)
        P = 0 if past_k is None else past_k.shape[2]
        if P:
            k_all, v_all = torch.cat([past_k, k], dim=2), torch.cat([past_v, v], dim=2)
        else:
            k_all, v_all = k, v
        n = x.shape[1]
        i = torch.arange(n, device=x.device)[:, None] + P  # absolute index of each new entry
        j = torch.arange(P + n, device=x.device)[None, :]
        mask = (j <= i) & (j > i - self.window)
        return self._attend(x, q, k_all, v_all, mask), k, v


class RetrievalLayer(nn.Module):
    """Pre-norm block: step tokens retrieve from all past entries (top-k, full or none)."""

    def __init__(self, d: int, n_heads: int, attention: str, k: int, dropout: float):
        super().__init__()
        self.norm_q, self.norm_mem, self.norm2 = nn.LayerNorm(d), nn.LayerNorm(d), nn.LayerNorm(d)
        self.attn = build_attention(attention, d_model=d, n_heads=n_heads, k=k, dropout=dropout)
        self.mlp = MLP(d, 4 * d, dropout)

    def memory_kv(self, entries, steps=None):
        return self.attn.memory_kv(self.norm_mem(entries), steps)

    def forward(self, x, own_mask, mem_k, mem_v, memory_mask, steps=None):
        x = x + self.attn(self.norm_q(x), own_mask, mem_k, mem_v, memory_mask, steps)
        return x + self.mlp(self.norm2(x))


@dataclass
class StreamingState:
    """The memory as explicit state: per local layer the last `window` keys/values; per retrieval
    layer the keys/values of every entry so far; entry times for the views."""

    local_k: list = field(default_factory=list)
    local_v: list = field(default_factory=list)
    retrieval_k: list = field(default_factory=list)
    retrieval_v: list = field(default_factory=list)
    num_entries: int = 0
    retrieval_keep: torch.Tensor | None = None  # (B, N) bool: entries retrieval may see (None: all)

    @property
    def empty(self) -> bool:
        return self.num_entries == 0


class MemoryTransformer(nn.Module):
    def __init__(self, d: int, n_heads: int, n_local: int, n_retrieval: int, window: int, attention: str,
                 k: int, dropout: float = 0.0):
        super().__init__()
        self.window = window
        self.local = nn.ModuleList(LocalLayer(d, n_heads, window, dropout) for _ in range(n_local))
        self.retrieval = nn.ModuleList(RetrievalLayer(d, n_heads, attention, k, dropout) for _ in range(n_retrieval))
        self.norm_out = nn.LayerNorm(d)

    # --- parallel (training) ---------------------------------------------------------------------
    def forward(self, entries, steps, entries_per_stride: int, query_strides, entry_valid=None,
                retrieval_valid=None, entry_steps=None, query_steps=None):
        """entries (B, N, D); steps (B, Q, T, D) the tokens of query strides `query_strides` (B, Q).

        A query at stride s sees entries of strides < s, i.e. indices < s * entries_per_stride;
        `retrieval_valid` (B, N) further limits what the retrieval layers see (keyframes).
        `entry_steps` (B, N) and `query_steps` (B, Q), the control steps of the entries and queries,
        give rotary time codes (None: none). Returns the step tokens after the last layer, (B, Q, T, D).
        """
        B, Q, T, D = steps.shape
        N = entries.shape[1]
        idx = torch.arange(N, device=entries.device)
        limit = (query_strides * entries_per_stride)[:, :, None]  # (B, Q, 1): entries before the stride
        past = idx[None, None, :] < limit  # (B, Q, N)
        if entry_valid is not None:
            past = past & entry_valid[:, None, :]
        recent = past & (idx[None, None, :] >= limit - self.window)
        expand = lambda m: m[:, :, None, :].expand(B, Q, T, N).reshape(B, 1, Q * T, N)  # noqa: E731
        x = steps.reshape(B, Q * T, D)
        token_steps = None if query_steps is None else query_steps[:, :, None].expand(B, Q, T).reshape(B, Q * T)
        for layer in self.local:
            entries_next, k, v = layer.entries(entries, steps=entry_steps)
            x = self._local_steps(layer, x, k, v, expand(recent), T, token_steps)
            entries = entries_next
        own = torch.block_diag(*[torch.ones(T, T, dtype=torch.bool, device=x.device)] * Q)
        kept = past if retrieval_valid is None else past & retrieval_valid[:, None, :]
        mem_mask = expand(kept)[:, 0]  # (B, Q*T, N)
        for layer in self.retrieval:
            mk, mv = layer.memory_kv(entries, entry_steps)
            x = layer(x, own, mk, mv, mem_mask, token_steps)
        return self.norm_out(x).view(B, Q, T, D)

    @staticmethod
    def _local_steps(layer, x, k, v, mask, T, steps=None):
        """Step tokens of Q strides (B, Q*T, D): each sees its recent entries and its own T tokens."""
        q, k_own, v_own = layer.qkv_of(x, steps)
        B, L, _ = x.shape
        own = torch.block_diag(*[torch.ones(T, T, dtype=torch.bool, device=x.device)] * (L // T))
        full_mask = torch.cat([mask, own.expand(B, 1, L, L)], dim=-1)
        return layer._attend(x, q, torch.cat([k, k_own], dim=2), torch.cat([v, v_own], dim=2), full_mask)

    # --- streaming (closed loop) -----------------------------------------------------------------
    def new_state(self) -> StreamingState:
        return StreamingState()

    def append_entries(self, state: StreamingState, entries: torch.Tensor, keep: torch.Tensor | None = None,
                       steps: torch.Tensor | None = None) -> StreamingState:
        """Write new entries (B, n, D) into the memory; `keep` (B, n) bool marks those retrieval may
        see (default: all); `steps` (B, n) their control steps (rotary time codes). Returns the
        updated state."""
        x = entries
        lk, lv = [], []
        for i, layer in enumerate(self.local):
            past_k = state.local_k[i] if state.local_k else None
            past_v = state.local_v[i] if state.local_v else None
            x, k, v = layer.entries(x, past_k, past_v, steps)
            k_all = k if past_k is None else torch.cat([past_k, k], dim=2)
            v_all = v if past_v is None else torch.cat([past_v, v], dim=2)
            lk.append(k_all[:, :, -self.window:])
            lv.append(v_all[:, :, -self.window:])
        rk, rv = [], []
        for i, layer in enumerate(self.retrieval):
            k, v = layer.memory_kv(x, steps)
            if state.retrieval_k:
                k, v = torch.cat([state.retrieval_k[i], k], dim=2), torch.cat([state.retrieval_v[i], v], dim=2)
            rk.append(k)
            rv.append(v)
        keep_all = state.retrieval_keep
        if keep is not None or keep_all is not None:
            B, n = entries.shape[:2]
            new = torch.ones(B, n, dtype=torch.bool, device=entries.device) if keep is None else keep
            old = torch.ones(B, state.num_entries, dtype=torch.bool, device=entries.device) if keep_all is None else keep_all
            keep_all = torch.cat([old, new], dim=1)
        return StreamingState(lk, lv, rk, rv, state.num_entries + entries.shape[1], keep_all)

    def query(self, state: StreamingState, steps: torch.Tensor, step: torch.Tensor | None = None) -> torch.Tensor:
        """The tokens (B, T, D) of the current step, given everything written so far -> (B, T, D);
        `step` (B,) its control step (rotary time codes)."""
        B, T, D = steps.shape
        x = steps
        token_steps = None if step is None else step[:, None].expand(B, T)
        own = torch.ones(T, T, dtype=torch.bool, device=x.device)
        for i, layer in enumerate(self.local):
            q, k_own, v_own = layer.qkv_of(x, token_steps)
            if state.empty:
                x = layer._attend(x, q, k_own, v_own, own)
            else:
                k = torch.cat([state.local_k[i], k_own], dim=2)
                v = torch.cat([state.local_v[i], v_own], dim=2)
                x = layer._attend(x, q, k, v, None)  # the cache holds exactly the visible window
        for i, layer in enumerate(self.retrieval):
            if state.empty:
                x = layer(x, own, None, None, None, token_steps)
            else:
                n = state.num_entries
                mask = (torch.ones(1, T, n, dtype=torch.bool, device=x.device) if state.retrieval_keep is None
                        else state.retrieval_keep[:, None, :].expand(B, T, n))
                x = layer(x, own, state.retrieval_k[i], state.retrieval_v[i], mask, token_steps)
        return self.norm_out(x)
