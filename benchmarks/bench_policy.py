"""Policy speed: per-query latency at batch 1 against memory size, training throughput, peak RSS.

    python benchmarks/bench_policy.py [--preset quick|paper] [--threads 1] [--out benchmarks/results/policy.json]

Latency is one closed-loop query after the memory already holds N entries: writing the previous
stride's 3 entries plus the query itself (the frozen backbone is timed in bench_encoder.py).
Target on the 2-core machine: under 10 ms per query at 3,840 entries.
"""

from __future__ import annotations

import argparse
import json
import resource
import time
from pathlib import Path

import numpy as np
import torch

from halo_policy.models import batch_keys as K
from halo_policy.models.policy import HaloPolicy
from halo_policy.models.registry import policy_config
from halo_policy.train.dataset import EpisodeArrays, make_batch

N_TOKENS, FEATURE_DIM = 16, 112  # EfficientNet-Lite0 block-10 tokens at 64 px
MEMORY_SIZES = (192, 768, 3840)
TARGET_MS = 10.0


def _obs(policy, rng):
    c = policy.config
    return {K.FEATURES: torch.from_numpy(rng.standard_normal((1, c.num_cameras, N_TOKENS, FEATURE_DIM), np.float32)),
            K.PROPRIO: torch.zeros(1, c.proprio_dim), K.TEXT: torch.arange(12)[None],
            K.TEXT_MASK: torch.ones(1, 12, dtype=torch.bool),
            K.ACTIONS_SINCE: torch.zeros(1, c.stride, c.action_dim)}


@torch.no_grad()
def query_latency_ms(policy, entries: int, repeats: int = 30) -> dict:
    rng = np.random.default_rng(0)
    policy.reset()
    strides = entries // policy.config.entries_per_stride
    obs = _obs(policy, rng)
    for _ in range(strides):  # fill the memory through the real closed-loop path
        policy.predict_action_chunk(obs)
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        policy.predict_action_chunk(obs)
        times.append((time.perf_counter() - t) * 1e3)
    return {"mean_ms": float(np.mean(times)), "p95_ms": float(np.percentile(times, 95)),
            "entries": int(policy.state.num_entries)}


def training_throughput(preset: str, batch: int, queries: int, frames: int, steps: int = 5) -> dict:
    policy = HaloPolicy(policy_config("halo", preset, feature_dim=FEATURE_DIM, n_tokens=N_TOKENS))
    opt = torch.optim.AdamW(policy.parameters(), lr=5e-4)
    rng = np.random.default_rng(0)
    eps = [EpisodeArrays(i, rng.standard_normal((frames, 2, N_TOKENS, FEATURE_DIM)).astype(np.float16),
                         np.zeros((frames, 8), np.float32), rng.uniform(-1, 1, (frames * 8, 4)).astype(np.float32),
                         np.arange(12), True) for i in range(batch)]
    b = make_batch(eps, rng, 8, policy.config.horizon, queries)
    policy.train()
    for i in range(steps + 1):
        if i == 1:
            t = time.perf_counter()
        loss, _ = policy(b)
        opt.zero_grad()
        loss.backward()
        opt.step()
    seconds = (time.perf_counter() - t) / steps
    return {"batch": batch, "queries_per_episode": queries, "memory_entries": frames * 3,
            "seconds_per_step": seconds, "query_steps_per_second": batch * queries / seconds}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--preset", default="quick", choices=("quick", "paper"))
    p.add_argument("--threads", type=int, default=1, help="torch threads (closed-loop workers use 1)")
    p.add_argument("--out", default="benchmarks/results/policy.json")
    args = p.parse_args()
    torch.set_num_threads(args.threads)

    latency = {}
    for name in ("halo", "standard_transformer"):
        policy = HaloPolicy(policy_config(name, args.preset, feature_dim=FEATURE_DIM, n_tokens=N_TOKENS)).eval()
        latency[name] = {str(n): query_latency_ms(policy, n) for n in MEMORY_SIZES}
    torch.set_num_threads(2)
    throughput = training_throughput(args.preset, batch=32, queries=64, frames=256)
    rss_mb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024

    print(f"per-query latency, batch 1, {args.threads} thread(s), preset {args.preset}")
    print(f"{'policy':<22}" + "".join(f"{n:>14}" for n in MEMORY_SIZES))
    for name, rows in latency.items():
        print(f"{name:<22}" + "".join(f"{rows[str(n)]['mean_ms']:>11.2f} ms" for n in MEMORY_SIZES))
    ok = latency["halo"]["3840"]["mean_ms"] < TARGET_MS
    print(f"target: halo under {TARGET_MS:.0f} ms at 3840 entries: {'ok' if ok else 'MISSED'}")
    print(f"training: batch {throughput['batch']} x {throughput['queries_per_episode']} queries, "
          f"{throughput['memory_entries']} entries: {throughput['seconds_per_step']:.2f} s/step, "
          f"{throughput['query_steps_per_second']:.0f} query steps/s (2 threads)")
    print(f"peak RSS {rss_mb:.0f} MB")
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps({"preset": args.preset, "threads": args.threads, "latency": latency,
                               "training": throughput, "peak_rss_mb": rss_mb, "target_ms": TARGET_MS}, indent=2) + "\n")
    print(f"written to {out}")


if __name__ == "__main__":
    main()
