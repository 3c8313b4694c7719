"""Expert episode lengths per task and preset, and the memory entries they put in an episode.

    python benchmarks/bench_episode_lengths.py [--seeds 5] [--presets quick paper]

Entries: one per camera and one for the actions every 8 control steps (3 per stride), as in the paper.
The design asks for about 192 entries (RetrieveObject, ReturnToContainer) and 768 (the other three) on
`paper`; HeatStove keeps the paper's 4-8 minute durations, so its memory grows beyond that.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np

import halo_policy.envs  # noqa: F401
from halo_policy.envs import make_env, task_ids
from halo_policy.data.rollout import MEMORY_STRIDE, run_expert

ENTRIES_PER_STRIDE = 3  # two cameras + the actions
DESIGN_ENTRIES = {"RetrieveObject-v1": 192, "ReturnToContainer-v1": 192, "StoreNObjects-v1": 768,
                  "HeatStove-v1": 768, "CollabStore-v1": 768}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--seeds", type=int, default=5)
    p.add_argument("--presets", nargs="+", default=["quick", "paper"])
    p.add_argument("--out", default="benchmarks/results/episode_lengths.json")
    args = p.parse_args()

    results = {}
    print(f"{'task':<22}{'preset':<8}{'steps mean':>11}{'min':>7}{'max':>7}{'entries':>9}{'design':>8}"
          f"{'success':>9}{'s/episode':>11}")
    for task in task_ids():
        for preset in args.presets:
            env = make_env(task, preset, render_every=10**9)
            t = time.perf_counter()
            runs = [run_expert(env, seed) for seed in range(args.seeds)]
            seconds = (time.perf_counter() - t) / args.seeds
            env.close()
            steps = np.array([r["steps"] for r in runs])
            entries = float(steps.mean() / MEMORY_STRIDE * ENTRIES_PER_STRIDE)
            row = {"steps_mean": float(steps.mean()), "steps_min": int(steps.min()), "steps_max": int(steps.max()),
                   "entries_mean": entries, "success_rate": float(np.mean([r["success"] for r in runs])),
                   "seconds_per_episode_no_render": seconds}
            results.setdefault(task, {})[preset] = row
            design = DESIGN_ENTRIES[task] if preset == "paper" else "-"
            print(f"{task:<22}{preset:<8}{row['steps_mean']:>11.0f}{row['steps_min']:>7}{row['steps_max']:>7}"
                  f"{entries:>9.0f}{design:>8}{row['success_rate']:>9.2f}{seconds:>11.2f}")
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps({"seeds": args.seeds, "memory_stride": MEMORY_STRIDE,
                               "entries_per_stride": ENTRIES_PER_STRIDE, "results": results}, indent=2) + "\n")
    print(f"\nwritten to {out}")


if __name__ == "__main__":
    main()
