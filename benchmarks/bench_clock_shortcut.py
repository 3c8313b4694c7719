"""Whether the clock alone tells the counting tasks' memory decisions (a shortcut around memory).

    python benchmarks/bench_clock_shortcut.py [--episodes 200] [--preset quick]
        [--out benchmarks/results/clock_shortcut.json]

Every policy's query tokens carry the control step (`PolicyConfig.use_time`), `no_memory` included.
Where the scripted expert's decisions come at steps that depend on the hidden count, a policy can
read the count off the clock instead of remembering it. Per task, over the expert's decisions
(every `mark_decision`-style decision point, seeds 40000 on): the accuracy of the best rule that sees
only the decision step (the majority answer per 8-step bin, fitted on the same decisions, so an
upper estimate) next to the majority answer's share. Near the majority share, the clock tells
nothing; near 1, it tells the answer.

- StoreNObjects: at each decision after a store, whether N are stored (press) or not (store another).
- CollabStore: at the robot's decision, how many blocks the partner stored (1-3).
"""

from __future__ import annotations

import argparse
import json
import platform
from collections import Counter, defaultdict
from pathlib import Path

import numpy as np

from halo_policy.envs import make_env

SEED0, BIN = 40000, 8


def decisions(task: str, preset: str, episodes: int) -> list[tuple[int, int]]:
    """(decision step, the right answer) for every decision of `episodes` expert episodes."""
    env = make_env(task, preset, render_every=10**9)
    out = []
    for i in range(episodes):
        env.reset(seed=SEED0 + i)
        expert = env.task.make_expert(np.random.default_rng(SEED0 + i))
        steps: list[int] = []
        expert.mark_decision = lambda: steps.append(env.step_count)  # every decision, not just the first
        done = False
        while not (done or expert.done):
            _, _, terminated, truncated, _ = env.step(expert.act())
            done = terminated or truncated
        hidden = env.task.hidden
        if task.startswith("StoreNObjects"):
            out += [(s, int(k + 1 == hidden["num_to_store"])) for k, s in enumerate(steps)]
        else:
            out += [(steps[0], int(hidden["partner_blocks"]))]
    env.close()
    return out


def clock_accuracy(rows: list[tuple[int, int]]) -> tuple[float, float]:
    """(accuracy of the majority answer per BIN-step bin of the decision step, majority share)."""
    bins: dict[int, Counter] = defaultdict(Counter)
    for step, answer in rows:
        bins[step // BIN][answer] += 1
    best = sum(c.most_common(1)[0][1] for c in bins.values()) / len(rows)
    majority = Counter(a for _, a in rows).most_common(1)[0][1] / len(rows)
    return best, majority


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--episodes", type=int, default=200)
    p.add_argument("--preset", default="quick")
    p.add_argument("--tasks", default="StoreNObjects-v1,CollabStore-v1")
    p.add_argument("--out", default="benchmarks/results/clock_shortcut.json")
    args = p.parse_args()
    results = {"machine": platform.node(), "preset": args.preset, "episodes": args.episodes, "tasks": {}}
    print(f"{'task':<20} {'decisions':>9} {'clock-only accuracy':>20} {'majority':>9}")
    for task in args.tasks.split(","):
        rows = decisions(task, args.preset, args.episodes)
        acc, majority = clock_accuracy(rows)
        results["tasks"][task] = {"decisions": len(rows), "clock_only_accuracy": acc, "majority": majority}
        print(f"{task:<20} {len(rows):>9} {acc:>20.2f} {majority:>9.2f}")
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(results, indent=2))
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
