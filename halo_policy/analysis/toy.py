"""The controlled k-versus-N study (paper, Appendix: the effect of k with context length N).

A synthetic retrieval problem where the number of bits a decision needs is set exactly: a memory of
N entries, `bits` of which are *keys* (flagged by a marker feature) each holding one bit of the
answer and the index of that bit; the other N - bits entries are distractors that look the same
(random bit index, random bit value, random noise) without the marker. The answer is the `bits`-bit
word, predicted as one logit per bit; a sample is right when every bit is (chance: 2^-bits).

Every cell (k, N, bits) trains the real retrieval backbone, `MemoryTransformer` with `topk`
attention (its retrieval layers; no local layers, whose windowed pass adds nothing here and costs
O(N^2) memory), from scratch on freshly drawn batches for a fixed number of updates, and is scored
on a held-out set drawn from another seed. The hypothesis under test: the k a decision needs
follows the bits it needs, not the context length N.

    result = run_toy(ToyConfig(ks=(1, 4), contexts=(64, 256), bits=(1, 4)))
    result["cells"][0]  # {"k": 1, "context": 64, "bits": 1, "accuracy": ..., "bit_accuracy": ..., ...}
"""

from __future__ import annotations

import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from halo_policy.models.transformer import MemoryTransformer

KIND = "halo.toy"


@dataclass
class ToyConfig:
    ks: tuple[int, ...] = (1, 2, 4, 8, 16)
    contexts: tuple[int, ...] = (64, 256, 1024)  # N, entries in the memory
    bits: tuple[int, ...] = (1, 2, 4, 8)  # information the answer needs: one key entry per bit
    d_model: int = 32
    n_heads: int = 4
    n_retrieval_layers: int = 2
    noise_dims: int = 4  # random features on every entry, keys and distractors alike
    steps: int = 300  # updates per cell at most
    batch_size: int = 16
    lr: float = 5e-3
    stop_accuracy: float = 0.98  # a cell stops early once its last 20 batches are answered this well
    # contexts grow geometrically from `curriculum_start` entries to N over the first half of the
    # updates (0: no curriculum). From scratch, hard top-k rarely has a key among its k at large N,
    # so neither the readout nor the straight-through gradient get a signal to learn from
    curriculum_start: int = 64
    eval_samples: int = 512
    seed: int = 0

    def __post_init__(self):
        for name in ("ks", "contexts", "bits"):
            values = tuple(int(v) for v in getattr(self, name))
            if not values or min(values) < 1:
                raise ValueError(f"ToyConfig.{name} must be a non-empty list of positive integers, got {values}")
            setattr(self, name, values)
        for name in ("d_model", "n_heads", "n_retrieval_layers", "steps", "batch_size", "eval_samples"):
            if getattr(self, name) < 1:
                raise ValueError(f"ToyConfig.{name} must be positive, got {getattr(self, name)}")
        if max(self.bits) > min(self.contexts):
            raise ValueError(f"ToyConfig: {max(self.bits)} bits need as many key entries, more than the smallest "
                             f"context {min(self.contexts)}")
        if self.d_model % self.n_heads:
            raise ValueError(f"ToyConfig.d_model ({self.d_model}) must be divisible by n_heads ({self.n_heads})")

    @property
    def max_bits(self) -> int:
        return max(self.bits)

    @property
    def entry_dim(self) -> int:
        return 1 + self.max_bits + self.noise_dims  # marker, signed one-hot bit, noise


def make_toy_batch(n: int, context: int, bits: int, max_bits: int, noise_dims: int,
                   g: torch.Generator) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """(entries (n, N, entry_dim), answer bits (n, bits) in {0, 1}, key positions (n, bits)).

    Entry layout: [marker, signed one-hot of the bit (+1 or -1 at the bit's index, max_bits wide),
    noise (noise_dims)]. Summing the selected keys' bit fields spells the answer: what a retrieval
    layer's values can carry, so the study measures retrieval, not decoding."""
    idx = torch.randint(0, max_bits, (n, context), generator=g)
    value = torch.randint(0, 2, (n, context), generator=g).float()
    marker = torch.zeros(n, context)
    answer = torch.randint(0, 2, (n, bits), generator=g).float()
    keys = torch.rand(n, context, generator=g).argsort(dim=1)[:, :bits]  # distinct positions
    rows = torch.arange(n)[:, None]
    marker[rows, keys] = 1.0
    idx[rows, keys] = torch.arange(bits).expand(n, bits)
    value[rows, keys] = answer
    signed = F.one_hot(idx, max_bits).float() * (2 * value - 1)[..., None]
    entries = torch.cat([marker[..., None], signed, torch.randn(n, context, noise_dims, generator=g)], dim=-1)
    return entries, answer, keys


class ToyRetriever(nn.Module):
    """Entry embedding, the memory transformer's top-k retrieval layers, one readout token, a bit head."""

    def __init__(self, entry_dim: int, bits: int, d: int, n_heads: int, n_retrieval: int, k: int):
        super().__init__()
        self.embed = nn.Linear(entry_dim, d)
        self.readout = nn.Parameter(torch.randn(1, 1, 1, d) * 0.02)
        self.backbone = MemoryTransformer(d, n_heads, n_local=0, n_retrieval=n_retrieval, window=1,
                                          attention="topk", k=k)
        self.head = nn.Linear(d, bits)

    def forward(self, entries: torch.Tensor) -> torch.Tensor:
        B, N, _ = entries.shape
        x = self.embed(entries)  # (B, N, d)
        strides = torch.full((B, 1), N, device=entries.device)  # the readout sees every entry
        out = self.backbone(x, self.readout.expand(B, 1, 1, -1), 1, strides)  # (B, 1, 1, d)
        return self.head(out[:, 0, 0])  # (B, bits) logits


def curriculum_context(cfg: ToyConfig, context: int, bits: int, step: int) -> int:
    """The context of training batch `step`: geometric growth to `context` over the first half."""
    start = max(bits, min(cfg.curriculum_start, context))
    half = cfg.steps // 2
    if not cfg.curriculum_start or step >= half or start >= context:
        return context
    return int(round(start * (context / start) ** (step / half)))


def train_cell(cfg: ToyConfig, k: int, context: int, bits: int) -> dict[str, Any]:
    """Train one cell from scratch and score it on held-out samples."""
    seed = cfg.seed * 1_000_003 + 7919 * k + 104_729 * context + bits
    torch.manual_seed(seed)
    model = ToyRetriever(cfg.entry_dim, bits, cfg.d_model, cfg.n_heads, cfg.n_retrieval_layers, k)
    opt = torch.optim.AdamW(model.parameters(), lr=cfg.lr, weight_decay=0.01)
    sched = torch.optim.lr_scheduler.OneCycleLR(opt, max_lr=cfg.lr, total_steps=cfg.steps, pct_start=0.1)
    g = torch.Generator().manual_seed(seed)
    t0 = time.perf_counter()
    model.train()
    losses, hits = [], []
    for step in range(cfg.steps):
        n_step = curriculum_context(cfg, context, bits, step)
        entries, answer, _ = make_toy_batch(cfg.batch_size, n_step, bits, cfg.max_bits, cfg.noise_dims, g)
        logits = model(entries)
        loss = F.binary_cross_entropy_with_logits(logits, answer)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        sched.step()
        losses.append(float(loss.detach()))
        hits.append(float(((logits.detach() > 0).float() == answer).all(dim=1).float().mean()) if n_step == context
                    else 0.0)
        if len(hits) >= 20 and np.mean(hits[-20:]) >= cfg.stop_accuracy:
            break
    train_s = time.perf_counter() - t0
    model.eval()
    g_eval = torch.Generator().manual_seed(10_000_000 + seed)  # never a training batch
    right, bit_right, total = 0, 0.0, 0
    with torch.no_grad():
        for start in range(0, cfg.eval_samples, 256):
            n = min(256, cfg.eval_samples - start)
            entries, answer, _ = make_toy_batch(n, context, bits, cfg.max_bits, cfg.noise_dims, g_eval)
            pred = (model(entries) > 0).float()
            right += int((pred == answer).all(dim=1).sum())
            bit_right += float((pred == answer).float().mean(dim=1).sum())
            total += n
    return {"k": k, "context": context, "bits": bits, "accuracy": right / total, "bit_accuracy": bit_right / total,
            "chance": 2.0 ** -bits, "final_loss": float(np.mean(losses[-20:])), "steps": len(losses), "train_s": train_s}


def _cell_job(args) -> dict[str, Any]:
    cfg, k, n, b = args
    torch.set_num_threads(1)
    return train_cell(cfg, k, n, b)


def run_toy(cfg: ToyConfig, progress: bool = True, say=print, workers: int = 1) -> dict[str, Any]:
    """Every cell of the grid (each seeded by its coordinates, so `workers` processes give the same
    numbers as one); returns {"kind", "config", "cells", "wall_s"}."""
    from halo_policy.workers import process_pool

    if workers < 1:
        raise ValueError(f"workers must be >= 1, got {workers}")
    t0 = time.perf_counter()
    grid = [(b, n, k) for b in cfg.bits for n in cfg.contexts for k in cfg.ks]
    jobs = [(cfg, k, n, b) for b, n, k in grid]
    cells = []

    def report(i, cell):
        if progress:
            say(f"[{i + 1}/{len(grid)}] bits {cell['bits']:>2}  N {cell['context']:>5}  k {cell['k']:>3}: accuracy "
                f"{cell['accuracy']:.3f} (bits right {cell['bit_accuracy']:.3f}, {cell['steps']} updates, "
                f"{cell['train_s']:.1f} s)")

    if workers == 1:
        threads = torch.get_num_threads()
        try:
            for i, job in enumerate(jobs):
                cells.append(_cell_job(job))
                report(i, cells[-1])
        finally:
            torch.set_num_threads(threads)
    else:
        with process_pool(workers) as pool:
            for i, cell in enumerate(pool.map(_cell_job, jobs)):
                cells.append(cell)
                report(i, cell)
    return {"kind": KIND, "config": asdict(cfg), "cells": cells, "wall_s": time.perf_counter() - t0}


def accuracy_grid(result: dict[str, Any], bits: int, field: str = "accuracy") -> np.ndarray:
    """(len(contexts), len(ks)) array of one bits value's cells."""
    cfg = result["config"]
    grid = np.full((len(cfg["contexts"]), len(cfg["ks"])), np.nan)
    for c in result["cells"]:
        if c["bits"] == bits:
            grid[cfg["contexts"].index(c["context"]), cfg["ks"].index(c["k"])] = c[field]
    return grid


def format_toy(result: dict[str, Any]) -> str:
    """One table per bits value: rows N, columns k, exact-answer accuracy."""
    cfg = result["config"]
    lines = []
    for b in cfg["bits"]:
        grid = accuracy_grid(result, b)
        lines.append(f"bits {b} (chance {2.0 ** -b:.3f}): accuracy, rows N, columns k")
        lines.append("      N  " + "  ".join(f"k={k:<4}" for k in cfg["ks"]))
        for n, row in zip(cfg["contexts"], grid):
            lines.append(f"  {n:>5}  " + "  ".join(f"{v:6.3f}" for v in row))
    lines.append(f"{len(result['cells'])} cells in {result['wall_s']:.1f} s")
    return "\n".join(lines)


def plot_toy(result: dict[str, Any], path: Path) -> Path:
    """Heat map per bits value (rows N, columns k), colour = exact-answer accuracy."""
    from halo_policy.plotting import pyplot, save_figure

    plt = pyplot()

    cfg = result["config"]
    nb = len(cfg["bits"])
    fig, axes = plt.subplots(1, nb, figsize=(2.2 + 2.4 * nb, 3.0), squeeze=False)
    im = None
    for col, (ax, b) in enumerate(zip(axes[0], cfg["bits"])):
        grid = accuracy_grid(result, b)
        im = ax.imshow(grid, vmin=0.0, vmax=1.0, cmap="viridis", aspect="auto")
        for (i, j), v in np.ndenumerate(grid):
            if np.isfinite(v):
                ax.text(j, i, f"{v:.2f}", ha="center", va="center", fontsize=7,
                        color="black" if v > 0.6 else "white")
        ax.set_xticks(range(len(cfg["ks"])), [str(k) for k in cfg["ks"]])
        ax.set_yticks(range(len(cfg["contexts"])), [str(n) for n in cfg["contexts"]] if col == 0 else [])
        ax.set_xlabel("k")
        ax.set_title(f"{b} bit{'s' if b > 1 else ''} (chance {2.0 ** -b:.2g})", fontsize=9)
    axes[0][0].set_ylabel("context N")
    fig.colorbar(im, ax=axes[0].tolist(), shrink=0.85, label="accuracy")
    fig.suptitle(f"toy retrieval: top-k memory transformer, {cfg['steps']} updates per cell at most", fontsize=9, y=1.03)
    return save_figure(fig, path, dpi=110, layout=False, bbox_inches="tight")
