"""Task suite v1's targets for the scripted experts: success, guessing, and grasps aimed 3 cm off.

    python benchmarks/bench_task_tolerance.py [--episodes 50] [--aim-seeds 6] [--preset quick]
        [--tasks RetrieveObject-v1,...] [--out benchmarks/results/task_tolerance.json]

Per task, on seeds no test uses (20000 on):
- the expert's success over `--episodes` episodes, with its 95% Wilson interval (target >= 0.98);
- the guessing expert's (the hidden variable drawn from its prior) success next to the memory
  question's chance (target: within 0.1 of it);
- the expert with every grasp, release and press aimed 3 cm off in x, in y and diagonally
  (`ScriptedExpert.aim_off`), `--aim-seeds` episodes per aim (target: all of them succeed).
Prints a table and writes the same figures as JSON.
"""

from __future__ import annotations

import argparse
import json
import platform
import time
from pathlib import Path

from tqdm import tqdm

import halo_policy.envs  # noqa: F401
from halo_policy.envs import make_env, resolve_config, task_ids
from halo_policy.data.rollout import run_expert
from halo_policy.eval.metrics import wilson_interval

SEED0 = 20000
AIMS = [(0.03, 0.0), (-0.03, 0.0), (0.0, 0.03), (0.0, -0.03), (0.03, 0.03), (-0.03, -0.03), (0.03, -0.03),
        (-0.03, 0.03)]


def chance(task: str, preset: str) -> float:
    """The memory decision's chance for a guess from the prior (what `guess_hidden` draws)."""
    c = resolve_config(task, preset)
    if task.startswith("RetrieveObject"):
        return 1 / c.num_slots
    if task.startswith("ReturnToContainer"):
        return 1 / c.num_plates
    if task.startswith("StoreNObjects"):
        return 1 / len(c.extra_objects)
    if task.startswith("CollabStore"):
        return 1 / c.total
    if task.startswith("HeatStove"):  # the on step guessed uniformly over the start delays
        return min(1.0, (2 * c.tolerance + 1) / (c.start_delay[1] - c.start_delay[0] + 1))
    raise ValueError(f"no chance formula for {task}")


def measure(task: str, preset: str, episodes: int, aim_seeds: int) -> dict:
    env = make_env(task, preset, render_every=10**9)
    t0 = time.perf_counter()
    seeds = range(SEED0, SEED0 + episodes)
    expert = [run_expert(env, s) for s in tqdm(seeds, desc=f"{task} expert", leave=False)]
    guess = [run_expert(env, s, reactive=True) for s in tqdm(seeds, desc=f"{task} guessing", leave=False)]
    aimed = {f"{dx * 100:+.0f},{dy * 100:+.0f} cm": sum(run_expert(env, SEED0 + 1000 + s, aim=(dx, dy))["success"]
                                                       for s in range(aim_seeds))
             for dx, dy in tqdm(AIMS, desc=f"{task} aimed off", leave=False)}
    env.close()
    wins = sum(r["success"] for r in expert)
    decided = [g["decision_correct"] for g in guess if g["decision_correct"] is not None]
    return {"task": task, "episodes": episodes, "expert_success": wins / episodes,
            "expert_ci95": list(wilson_interval(wins, episodes)),
            "expert_failures": [r["failure"]["detail"] for r in expert if not r["success"]],
            "guess_success": sum(g["success"] for g in guess) / episodes,
            "guess_decision_accuracy": sum(decided) / len(decided) if decided else None,
            "chance": chance(task, preset), "aim_seeds": aim_seeds, "aimed_success": aimed,
            "aimed_all": sum(aimed.values()) == aim_seeds * len(AIMS),
            "mean_steps": sum(r["steps"] for r in expert) / episodes, "seconds": time.perf_counter() - t0}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--episodes", type=int, default=50)
    ap.add_argument("--aim-seeds", type=int, default=6)
    ap.add_argument("--preset", default="quick")
    ap.add_argument("--tasks", default=",".join(task_ids()))
    ap.add_argument("--out", default="benchmarks/results/task_tolerance.json")
    args = ap.parse_args()
    rows = [measure(t, args.preset, args.episodes, args.aim_seeds) for t in args.tasks.split(",")]
    head = f"{'task':<22} {'expert':>7} {'95% CI':>13} {'guess':>6} {'chance':>6} {'aimed 3 cm off':>15} {'steps':>6}"
    print(head + "\n" + "-" * len(head))
    for r in rows:
        lo, hi = r["expert_ci95"]
        aimed = f"{sum(r['aimed_success'].values())}/{r['aim_seeds'] * len(AIMS)}"
        print(f"{r['task']:<22} {r['expert_success']:>7.2f} [{lo:.2f}, {hi:.2f}] {r['guess_success']:>6.2f} "
              f"{r['chance']:>6.2f} {aimed:>15} {r['mean_steps']:>6.0f}")
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps({"preset": args.preset, "machine": platform.node(), "tasks": rows}, indent=2) + "\n")
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
