"""The scripted expert's success under each drift stressor, per task (what a policy could reach).

    python benchmarks/bench_stressors.py [--episodes 20] [--out benchmarks/results/stressors.json]

The expert reads the true state, so only the physical stressors (action noise, pushes) can make it
fail; observation noise and lighting are listed to show that they do not. The `stressed` condition of
`halo bench` uses `DEFAULT_STRESS` (all of them at once).
"""

from __future__ import annotations

import argparse
import json
import platform
from pathlib import Path

import numpy as np

import halo_policy.envs  # noqa: F401
from halo_policy.envs import make_env, task_ids
from halo_policy.data.rollout import run_expert
from halo_policy.envs.stressors import DEFAULT_STRESS, StressedEnv, Stressors

LEVELS = {
    "clean": Stressors(),
    "action_noise=0.1": Stressors(action_noise=0.1),
    "action_noise=0.2": Stressors(action_noise=0.2),
    "push_prob=0.01": Stressors(push_prob=0.01),
    "push_prob=0.03": Stressors(push_prob=0.03),
    "obs_noise+lighting": Stressors(obs_noise=0.02, lighting=0.3),
    "default (all)": DEFAULT_STRESS,
}
SEED0 = 5000  # disjoint from the tests' seeds


def success_rate(task: str, stressors: Stressors, episodes: int) -> float:
    env = make_env(task, "quick", render_every=10**9)
    env = StressedEnv(env, stressors) if stressors.active else env
    wins = [run_expert(env, s)["success"] for s in range(SEED0, SEED0 + episodes)]
    env.close()
    return float(np.mean(wins))


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--episodes", type=int, default=20)
    p.add_argument("--out", default="benchmarks/results/stressors.json")
    args = p.parse_args()
    results = {t: {name: success_rate(t, s, args.episodes) for name, s in LEVELS.items()} for t in task_ids()}
    header = f"{'task':<22}" + "".join(f"{n:>20}" for n in LEVELS)
    print(header)
    print("-" * len(header))
    for task, r in results.items():
        print(f"{task:<22}" + "".join(f"{r[n]:>20.2f}" for n in LEVELS))
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps({"episodes": args.episodes, "machine": platform.platform(),
                               "levels": {n: s.to_dict() for n, s in LEVELS.items()}, "expert_success": results},
                              indent=2))
    print(f"written to {out}")


if __name__ == "__main__":
    main()
