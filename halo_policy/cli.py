"""`halo` command line: parses arguments, then calls the library. Errors print one line and exit 2."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

PRESETS = ("quick", "paper")
QUICK_EPISODES = 10  # per task, for `halo run --preset quick`


def _cmd_envs(args) -> None:
    from halo_policy.envs import get_spec, resolve_config, task_ids

    rows = []
    for env_id in task_ids():
        spec = get_spec(env_id)
        rows.append((env_id, spec.memory_type, str(resolve_config(env_id, "quick").max_steps),
                     str(resolve_config(env_id, "paper").max_steps), spec.description))
    _print_table(("id", "memory", "quick max steps", "paper max steps", "task"), rows)


def _cmd_collect(args) -> dict:
    from halo_policy.data.collect import CollectionSpec, collect

    spec = CollectionSpec(task=args.task, preset=args.preset, episodes=args.episodes, out=Path(args.out),
                          seed=args.seed, workers=args.workers, video=args.video, image_size=args.image_size)
    summary = collect(spec, progress=not args.no_progress)
    print(f"{args.task}: {summary['episodes']} episodes in {args.out} "
          f"({summary['collected_now']} collected now, {summary['resumed_from']} already there)")
    print(f"expert_success_rate    {summary['expert_success_rate']:.3f}")
    print(f"reactive_success_rate  {summary['reactive_success_rate']:.3f}  (the expert guessing instead of remembering)")
    return summary


def _cmd_data_info(args) -> None:
    from halo_policy.data import dataset_summary, format_summary

    _require_dataset(args.dir)
    summary = dataset_summary(args.dir)
    print(format_summary(summary))
    if args.json:
        _write_json(args.json, summary)


def _cmd_data_validate(args) -> None:
    from halo_policy.data import format_problems, validate_dataset

    _require_dataset(args.dir)
    problems = validate_dataset(args.dir, check_data=args.deep)
    print(format_problems(problems))
    if any(p.severity == "error" for p in problems):
        sys.exit(1)


def _cmd_run(args) -> None:
    """The main job. For now: collect demonstrations for every task and summarise them."""
    from halo_policy.data import dataset_summary
    from halo_policy.envs import task_ids

    out = Path(args.out)
    episodes = args.episodes or (QUICK_EPISODES if args.preset == "quick" else 50)
    report = {}
    for env_id in task_ids():
        ns = argparse.Namespace(task=env_id, preset=args.preset, episodes=episodes, out=out / "data" / env_id,
                                seed=args.seed, workers=args.workers, video=args.video, image_size=64,
                                no_progress=args.no_progress)
        summary = _cmd_collect(ns)
        info = dataset_summary(ns.out)
        report[env_id] = {**summary, "steps": info.get("total_steps"), "bytes": info.get("bytes_on_disk")}
    rows = [(k, str(v["episodes"]), f"{v['expert_success_rate']:.2f}", f"{v['reactive_success_rate']:.2f}",
             str(v["steps"]), f"{(v['bytes'] or 0) / 1e6:.1f}") for k, v in report.items()]
    print()
    _print_table(("task", "episodes", "expert success", "guessing success", "steps", "MB"), rows)
    _write_json(out / "report.json", report)
    print(f"\nreport written to {out / 'report.json'}")


# --- helpers ----------------------------------------------------------------------------------
def _require_dataset(directory: str) -> None:
    if not Path(directory).is_dir():
        raise ValueError(f"dataset directory {directory!r} does not exist")


def _write_json(path, obj) -> None:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(path.suffix + ".tmp")
    tmp.write_text(json.dumps(obj, indent=2, default=str) + "\n")
    tmp.replace(path)


def _print_table(header, rows) -> None:
    widths = [max(len(str(x)) for x in col) for col in zip(header, *rows)]
    line = "  ".join(f"{h:<{w}}" for h, w in zip(header, widths)).rstrip()
    print(line)
    print("-" * len(line))
    for row in rows:
        print("  ".join(f"{c:<{w}}" for c, w in zip(row, widths)).rstrip())


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="halo", description="HALO: memory tasks, demonstrations, policies")
    sub = p.add_subparsers(dest="command", required=True)

    sub.add_parser("envs", help="list the registered memory tasks").set_defaults(fn=_cmd_envs)

    c = sub.add_parser("collect", help="record scripted-expert demonstrations")
    c.add_argument("--task", required=True)
    c.add_argument("--episodes", type=int, required=True)
    c.add_argument("--preset", default="quick", choices=PRESETS)
    c.add_argument("--out", required=True)
    c.add_argument("--seed", type=int, default=0)
    c.add_argument("--workers", type=int, default=1)
    c.add_argument("--image-size", type=int, default=64, choices=(64, 96))
    c.add_argument("--video", action="store_true", help="also write an MP4 of both cameras per episode")
    c.add_argument("--no-progress", action="store_true")
    c.set_defaults(fn=_cmd_collect)

    d = sub.add_parser("data", help="inspect a dataset").add_subparsers(dest="data_command", required=True)
    i = d.add_parser("info", help="print the dataset's summary")
    i.add_argument("dir")
    i.add_argument("--json", help="also write the summary to this JSON file")
    i.set_defaults(fn=_cmd_data_info)
    v = d.add_parser("validate", help="report truncated or corrupted episode files by name")
    v.add_argument("dir")
    v.add_argument("--deep", action="store_true", help="also decompress every array")
    v.set_defaults(fn=_cmd_data_validate)

    r = sub.add_parser("run", help="the main job on a preset (for now: demonstrations for every task)")
    r.add_argument("--preset", default="quick", choices=PRESETS)
    r.add_argument("--out", default="runs/quick")
    r.add_argument("--episodes", type=int, default=None, help=f"per task (quick: {QUICK_EPISODES}, paper: 50)")
    r.add_argument("--seed", type=int, default=0)
    r.add_argument("--workers", type=int, default=2)
    r.add_argument("--video", action="store_true")
    r.add_argument("--no-progress", action="store_true")
    r.set_defaults(fn=_cmd_run)
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        args.fn(args)
    except ValueError as e:  # our clear input errors (DatasetError included): one line, no traceback
        print(f"halo: error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("halo: interrupted; rerun the same command to resume", file=sys.stderr)
        return 130
    return 0


if __name__ == "__main__":
    sys.exit(main())
