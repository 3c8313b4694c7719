"""Control steps per second for every task: no rendering, both cameras every 8 steps, every step.

    python benchmarks/bench_envs.py [--steps 400] [--preset quick] [--out benchmarks/results/envs.json]

Target on the 2-core CI machine: >= 300 steps/s per process when rendering every 8 steps (how the
policy runs: it renders, encodes and infers at the memory stride). Actions come from the scripted
expert, so contacts and grasps are exercised as in a demonstration.
"""

from __future__ import annotations

import argparse
import json
import platform
import time
from pathlib import Path

import numpy as np

import halo_policy.envs  # noqa: F401
from halo_policy.envs import make_env, task_ids

MODES = {"no_render": 10**9, "render_every_8": 8, "render_every_1": 1}
TARGET = 300.0


def steps_per_second(task: str, preset: str, render_every: int, steps: int, seed: int = 0) -> float:
    env = make_env(task, preset, render_every=render_every)
    env.reset(seed=seed)
    expert = env.task.make_expert(np.random.default_rng(seed))
    done_steps, elapsed = 0, 0.0
    while done_steps < steps:
        action = expert.act()
        t = time.perf_counter()
        _, _, terminated, truncated, _ = env.step(action)
        elapsed += time.perf_counter() - t
        done_steps += 1
        if terminated or truncated or expert.done:  # start another episode: time only env.step
            seed += 1
            env.reset(seed=seed)
            expert = env.task.make_expert(np.random.default_rng(seed))
    env.close()
    return done_steps / elapsed


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--steps", type=int, default=400)
    p.add_argument("--preset", default="quick")
    p.add_argument("--out", default="benchmarks/results/envs.json")
    args = p.parse_args()

    results = {}
    for task in task_ids():
        results[task] = {mode: steps_per_second(task, args.preset, every, args.steps) for mode, every in MODES.items()}
    header = f"{'task':<22}" + "".join(f"{m:>16}" for m in MODES) + "   target (every 8)"
    print(header)
    print("-" * len(header))
    for task, r in results.items():
        ok = "ok" if r["render_every_8"] >= TARGET else "BELOW"
        print(f"{task:<22}" + "".join(f"{r[m]:>16.0f}" for m in MODES) + f"   {ok} (>= {TARGET:.0f})")
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps({"unit": "control steps per second", "preset": args.preset, "steps": args.steps,
                               "machine": platform.platform(), "target_render_every_8": TARGET,
                               "results": results}, indent=2) + "\n")
    print(f"\nwritten to {out}")


if __name__ == "__main__":
    main()
