"""Frozen-backbone throughput (images/s) at 64 and 96 px, batch 128, 2 threads; and a cache build.

    python benchmarks/bench_encoder.py [--sizes 64 96] [--batch 128] [--threads 2 [1 ...]] [--reps 5]
                                       [--out benchmarks/results/encoder.json]

Rows: the default backbone (efficientnet_lite0@block10, channels-last), the same with
contiguous (NCHW) memory, and the full network up to the 1280-channel head, so the choice of
tap and layout can be checked on the machine at hand. ``cache build`` times
``encode_dataset`` end to end (HDF5 read + gzip decode, encode, fp16 memmap write) on a
synthetic dataset. Images/s is the median over ``--reps`` timed batches after one warm-up;
``best`` is the fastest batch, less disturbed by other processes on a shared machine; the load
average before and after is recorded, since OpenMP threads that wait for a busy core can make
2 threads slower than 1 there (``--threads 2 1`` shows it).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

from halo_policy.data import Episode, write_episode
from halo_policy.data.feature_cache import encode_dataset
from halo_policy.models.vision import FrozenBackbone, build_backbone

VARIANTS = [  # (label, backbone name, channels_last)
    ("block10", "efficientnet_lite0", True),
    ("block10 NCHW", "efficientnet_lite0", False),
    ("head", "efficientnet_lite0@head", True),
]


def with_layout(backbone: FrozenBackbone, channels_last: bool) -> FrozenBackbone:
    backbone.channels_last = channels_last
    backbone.trunk.to(memory_format=torch.channels_last if channels_last else torch.contiguous_format)
    return backbone


def images_per_s(backbone: FrozenBackbone, size: int, batch: int, reps: int) -> tuple[float, float]:
    """(median, best) images/s over ``reps`` batches."""
    images = np.random.default_rng(0).integers(0, 256, (batch, size, size, 3), dtype=np.uint8)
    backbone.encode(images)  # warm-up: oneDNN picks kernels on first call
    times = []
    for _ in range(reps):
        t = time.perf_counter()
        backbone.encode(images)
        times.append(time.perf_counter() - t)
    return batch / statistics.median(times), batch / min(times)


def synthetic_episode(seed: int, frames: int, size: int, cameras: tuple[str, ...] = ("agentview", "wrist")) -> Episode:
    rng = np.random.default_rng(seed)
    F, T, C = frames, frames, len(cameras)
    return Episode(
        task="bench", preset="bench", seed=seed, instruction="", success=True, cameras=list(cameras),
        frames={cam: rng.integers(0, 256, (F, size, size, 3), dtype=np.uint8) for cam in cameras},
        frame_steps=np.arange(F, dtype=np.int32), proprio=np.zeros((T, 8), np.float32),
        actions=np.zeros((T, 4), np.float32), object_names=[], object_positions=np.zeros((T, 0, 3), np.float32),
        object_boxes=np.zeros((F, C, 0, 4), np.int16), object_pixels=np.zeros((F, C, 0), np.int32),
        gripper=np.zeros(T, np.float32), cue_visible=np.zeros(F, bool), events=[], hidden={}, decision_step=0,
    )


def cache_build(backbone: FrozenBackbone, size: int, batch: int, episodes: int = 4, frames: int = 96) -> dict:
    """encode_dataset on a synthetic dataset: the throughput `halo encode` sees."""
    with tempfile.TemporaryDirectory() as tmp:
        for i in range(episodes):
            write_episode(tmp, i, synthetic_episode(i, frames, size))
        summary = encode_dataset(tmp, backbone, batch_size=batch, progress=False)
    return summary


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--sizes", type=int, nargs="+", default=[64, 96])
    p.add_argument("--batch", type=int, default=128)
    p.add_argument("--threads", type=int, nargs="+", default=[2], help="one or more torch thread counts")
    p.add_argument("--reps", type=int, default=5)
    p.add_argument("--out", default="benchmarks/results/encoder.json")
    args = p.parse_args()

    load_before = os.getloadavg()
    rows = []
    for threads in args.threads:
        torch.set_num_threads(threads)
        for size in args.sizes:
            for label, name, channels_last in VARIANTS:
                backbone = with_layout(build_backbone(name), channels_last)
                median, best = images_per_s(backbone, size, args.batch, args.reps)
                rows.append({"threads": threads, "size": size, "variant": label, "identity": backbone.identity(),
                             "channels_last": channels_last, "n_tokens": backbone.num_tokens(size),
                             "feature_dim": backbone.feature_dim, "images_per_s": round(median, 1),
                             "best_images_per_s": round(best, 1)})
            backbone = build_backbone("efficientnet_lite0")
            summary = cache_build(backbone, size, args.batch)
            rows.append({"threads": threads, "size": size, "variant": "cache build", "identity": backbone.identity(),
                         "channels_last": True, "n_tokens": summary["n_tokens"], "feature_dim": summary["feature_dim"],
                         "images_per_s": summary["images_per_s"], "best_images_per_s": None,
                         "images": summary["frames_encoded"]})
    load_after = os.getloadavg()

    header = f"{'threads':>7}{'px':>5}  {'variant':<14}{'tokens':>10}{'images/s':>10}{'best':>8}"
    print(f"EfficientNet-Lite0, batch {args.batch}, torch {torch.__version__}, "
          f"load average {load_before[0]:.1f} -> {load_after[0]:.1f} on {os.cpu_count()} CPUs")
    print(header)
    print("-" * len(header))
    for r in rows:
        tokens = f"{r['n_tokens']}x{r['feature_dim']}"
        best = f"{r['best_images_per_s']:8.0f}" if r["best_images_per_s"] else ""
        print(f"{r['threads']:>7}{r['size']:>5}  {r['variant']:<14}{tokens:>10}{r['images_per_s']:>10.0f}{best}")
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps({"unit": "images per second", "batch": args.batch, "reps": args.reps,
                               "torch": torch.__version__, "cpus": os.cpu_count(),
                               "load_average_1min": [round(load_before[0], 2), round(load_after[0], 2)],
                               "machine": platform.platform(), "results": rows}, indent=2) + "\n")
    print(f"\nwritten to {out}")


if __name__ == "__main__":
    main()
