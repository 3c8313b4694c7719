"""Recurrent memories in place of retrieval (the paper's LSTM and Mamba baselines).

The retrieval layer's memory values are read by a causal scan over the entries in time order
instead of by attention: each step token receives the scan's state after the last entry it may see
(beside dense attention over its own tokens). Streaming and the parallel pass scan the same
entries, so they agree like every attention variant (tests/test_policy.py).

- `lstm`: an LSTM over the entries.
- `merged` (the `token_merging` policy): a fixed budget of k slots kept by merging the most
  similar temporally adjacent entries.
- `mamba`: a selective state-space scan (Mamba's S6 block: input-dependent step size, B and C, a
  causal depthwise convolution and a SiLU gate), in pure PyTorch so it runs on the CPU; it is a
  sequential loop over entries, which is fine at our memory lengths (hundreds of entries).
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import nn

from halo_policy.models.attention import MemoryAttention, register_attention


class _ScanMemory(MemoryAttention):
    rotary = False  # the scan reads the entries in order; rotated values would tell absolute time
    def scan(self, x: torch.Tensor) -> torch.Tensor:
        """(B, N, D) entries in time order -> (B, N, D) the state after each."""
        raise NotImplementedError

    def attend(self, q, k_own, v_own, own_mask, mem_k, mem_v, memory_mask):
        B, H, N, dh = mem_v.shape
        states = self.scan(mem_v.transpose(1, 2).reshape(B, N, H * dh))  # (B, N, D)
        seen = memory_mask.expand(B, -1, -1).sum(-1)  # (B, Lq): entries each query may see (a prefix)
        last = (seen - 1).clamp_min(0)
        summary = states.gather(1, last[..., None].expand(-1, -1, H * dh)) * (seen > 0)[..., None].float()
        summary = summary.view(B, -1, H, dh).transpose(1, 2)  # (B, H, Lq, dh)
        return self.attend_own(q, k_own, v_own, own_mask) + summary


@register_attention("lstm")
class LSTMMemory(_ScanMemory):
    def __init__(self, d_model: int, n_heads: int, k: int = 8, dropout: float = 0.0):
        super().__init__(d_model, n_heads, k, dropout)
        self.lstm = nn.LSTM(d_model, d_model, batch_first=True)
        # the forget gate starts open (bias 1, Jozefowicz et al. 2015), not at 0.5: a memory that halves
        # every entry forgets a stride back in a few entries. PyTorch orders the gates (i, f, g, o)
        with torch.no_grad():
            self.lstm.bias_ih_l0[d_model:2 * d_model].fill_(1.0)
            self.lstm.bias_hh_l0[d_model:2 * d_model].zero_()

    def scan(self, x):
        return self.lstm(x)[0]


@register_attention("mamba")
class MambaMemory(_ScanMemory):
    def __init__(self, d_model: int, n_heads: int, k: int = 8, dropout: float = 0.0, state: int = 16,
                 conv: int = 4):
        super().__init__(d_model, n_heads, k, dropout)
        inner = 2 * d_model
        self.in_proj = nn.Linear(d_model, 2 * inner)
        self.conv = nn.Conv1d(inner, inner, conv, groups=inner, padding=conv - 1)
        # Mamba's initialisation (Gu and Dao 2023, the reference code): step sizes through a rank
        # ceil(d/16) projection whose bias puts softplus(dt) log-uniform in [1e-3, 1e-1], so the
        # slowest states keep 0.90-0.999 of themselves per entry; A from S4D-real (-1 ... -state)
        self.dt_rank = math.ceil(d_model / 16)
        self.x_proj = nn.Linear(inner, self.dt_rank + 2 * state)  # step size, B, C
        self.dt_proj = nn.Linear(self.dt_rank, inner)
        with torch.no_grad():
            bound = self.dt_rank ** -0.5
            self.dt_proj.weight.uniform_(-bound, bound)
            dt = torch.exp(torch.rand(inner) * (math.log(1e-1) - math.log(1e-3)) + math.log(1e-3))
            self.dt_proj.bias.copy_(dt + torch.log(-torch.expm1(-dt)))  # the inverse of softplus
        self.A_log = nn.Parameter(torch.log(torch.arange(1, state + 1, dtype=torch.float32)).repeat(inner, 1))
        self.D = nn.Parameter(torch.ones(inner))
        self.out_proj = nn.Linear(inner, d_model)
        self.state = state

    def scan(self, x):
        B, N, _ = x.shape
        u, z = self.in_proj(x).chunk(2, dim=-1)  # (B, N, E) each
        u = F.silu(self.conv(u.transpose(1, 2))[..., :N].transpose(1, 2))  # causal: drop the right padding
        dt, Bs, Cs = self.x_proj(u).split([self.dt_rank, self.state, self.state], dim=-1)
        dt = F.softplus(self.dt_proj(dt))  # (B, N, E)
        A = -self.A_log.exp()  # (E, S)
        h = x.new_zeros(B, u.shape[-1], self.state)
        ys = []
        for t in range(N):
            h = torch.exp(dt[:, t, :, None] * A) * h + (dt[:, t] * u[:, t])[..., None] * Bs[:, t, None, :]
            ys.append((h * Cs[:, t, None, :]).sum(-1))
        y = torch.stack(ys, dim=1) + u * self.D
        return self.out_proj(y * F.silu(z))


@register_attention("merged")
class TokenMergingMemory(MemoryAttention):
    """A fixed budget of k memory slots kept by merging (MemoryVLA-like token merging): entries are
    appended in time order, and whenever there are more than k the two temporally adjacent slots whose
    keys are most alike (cosine) are merged into their count-weighted mean. A query attends densely to
    the merged slots of its own past and to its own tokens. The merge depends only on the entries, so
    the parallel pass (snapshots at each query's prefix) and streaming (all entries so far) agree."""

    def _merged(self, k: torch.Tensor, v: torch.Tensor, prefixes: list[int]) -> dict[int, tuple]:
        """k, v (H, N, dh) of one episode -> {prefix length: (keys (H, m, dh), values (H, m, dh))}."""
        keys, vals, counts, out = [], [], [], {}
        wanted = set(prefixes)
        for n in range(k.shape[1]):
            keys.append(k[:, n])
            vals.append(v[:, n])
            counts.append(1.0)
            while len(keys) > self.k:
                K_ = F.normalize(torch.stack(keys, 0).flatten(1), dim=-1)  # (m, H * dh)
                sim = (K_[:-1] * K_[1:]).sum(-1)
                i = int(sim.argmax())
                a, b = counts[i], counts[i + 1]
                keys[i] = (a * keys[i] + b * keys[i + 1]) / (a + b)
                vals[i] = (a * vals[i] + b * vals[i + 1]) / (a + b)
                counts[i] = a + b
                del keys[i + 1], vals[i + 1], counts[i + 1]
            if n + 1 in wanted:
                out[n + 1] = (torch.stack(keys, 1), torch.stack(vals, 1))
        return out

    def attend(self, q, k_own, v_own, own_mask, mem_k, mem_v, memory_mask):
        B, H, Lq, dh = q.shape
        seen = memory_mask.expand(B, -1, -1).sum(-1)  # (B, Lq): each query's past is a prefix
        y = torch.zeros_like(q)
        for b in range(B):
            lengths = seen[b].tolist()
            snaps = self._merged(mem_k[b], mem_v[b], [n for n in set(lengths) if n > 0])
            for n in set(lengths):
                rows = torch.nonzero(seen[b] == n).flatten()
                kk, vv = (k_own[b], v_own[b]) if n == 0 else (
                    torch.cat([snaps[n][0], k_own[b]], 1), torch.cat([snaps[n][1], v_own[b]], 1))
                m = 0 if n == 0 else snaps[n][0].shape[1]
                mask = torch.cat([torch.ones(len(rows), m, dtype=torch.bool, device=q.device), own_mask[rows]], dim=-1)
                y[b, :, rows] = F.scaled_dot_product_attention(q[b, :, rows], kk, vv, attn_mask=mask)
        return y
