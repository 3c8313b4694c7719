"""Offline VQA generation speed: kept pairs per second per task, end to end (read, describe, synthesise,
judge, write the gzip question file and the summary).

    python benchmarks/bench_vqa.py [--data DIR ...] [--episodes 10] [--out benchmarks/results/vqa.json]

Without --data it first collects `--episodes` quick-preset demonstrations per task into a temporary
directory (not timed). Target: >= 2,000 kept pairs per second on the 2-core CI machine.
"""

from __future__ import annotations

import argparse
import json
import platform
import tempfile
from pathlib import Path

from halo_policy.data import DatasetStore
from halo_policy.data.collect import CollectionSpec, collect
from halo_policy.envs import task_ids
from halo_policy.vqa import VQASpec, generate_vqa

TARGET = 2000.0


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--data", nargs="*", default=None, help="dataset directories (default: collect quick ones)")
    p.add_argument("--episodes", type=int, default=10, help="episodes per task when collecting")
    p.add_argument("--questions-per-episode", type=int, default=None,
                   help="query frames drawn per episode (default: the task's own, TaskProfile.offline_draws)")
    p.add_argument("--out", default="benchmarks/results/vqa.json")
    args = p.parse_args()

    with tempfile.TemporaryDirectory() as tmp:
        dirs = [Path(d) for d in args.data] if args.data else []
        if not dirs:
            for task in task_ids():
                dirs.append(Path(tmp) / task)
                collect(CollectionSpec(task, "quick", episodes=args.episodes, out=dirs[-1]), progress=False)
        results = {}
        for d in dirs:
            s = generate_vqa(VQASpec(data=d, out=Path(tmp) / "out" / f"{d.name}.jsonl.gz",
                                     questions_per_episode=args.questions_per_episode))
            results[s["task"]] = {"data": str(d), "episodes": len(DatasetStore(d)), "generated": s["generated"],
                                  "kept": s["kept"], "filtered_share": s["filtered_share"], "seconds": s["seconds"],
                                  "kept_per_second": s["kept_per_second"]}

    header = f"{'task':<22}{'episodes':>9}{'generated':>11}{'kept':>8}{'filtered':>10}{'seconds':>9}{'kept/s':>9}  target"
    print(header)
    print("-" * len(header))
    for task, r in results.items():
        ok = "ok" if r["kept_per_second"] >= TARGET else "BELOW"
        print(f"{task:<22}{r['episodes']:>9}{r['generated']:>11}{r['kept']:>8}{r['filtered_share']:>10.1%}"
              f"{r['seconds']:>9.2f}{r['kept_per_second']:>9.0f}  {ok}")
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps({"machine": platform.platform(), "processor": platform.processor(),
                               "target_kept_per_second": TARGET, "results": results}, indent=2) + "\n")
    print(f"written to {out}")


if __name__ == "__main__":
    main()
