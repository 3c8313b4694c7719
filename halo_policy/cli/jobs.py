"""`halo run` (the main job) and `halo bench` (the paper's tables)."""

from __future__ import annotations

from pathlib import Path

from halo_policy.presets import NAMES as PRESETS

DEVICE_HELP = ("training's and evaluation's: auto (a CUDA GPU when present: bf16 training, evaluation in one "
               "process), cpu, cuda or cuda:N")


def _cmd_run(args) -> None:
    """The main job: demonstrations, VQA pairs, HALO and the memoryless control trained and evaluated
    on every task, a report (table, JSON, plot). Rerun the same command to resume."""
    from halo_policy.pipeline import JobSpec, format_report, run_job

    spec = JobSpec(out=Path(args.out), preset=args.preset, tasks=args.task or [], episodes=args.episodes,
                   train_minutes=args.train_minutes, eval_episodes=args.eval_episodes, seed=args.seed,
                   workers=args.workers, progress=not args.no_progress, device=args.device)
    report = run_job(spec)
    print()
    print(format_report(report))
    print(f"\nreport written to {spec.out / 'report.json'} and {spec.out / 'report.png'}")


def _cmd_bench(args) -> None:
    """The paper's tables on our tasks: every task x policy x seed cell trained and evaluated."""
    from halo_policy.bench import BenchSpec, format_tables, run_bench

    spec = BenchSpec(out=Path(args.out), preset=args.preset, tasks=args.tasks or [],
                     **({"policies": args.policies} if args.policies else {}), seeds=args.seeds,
                     conditions=args.conditions,
                     episodes=args.episodes, train_minutes=args.train_minutes, eval_episodes=args.eval_episodes,
                     jobs=args.jobs, workers=args.workers, progress=not args.no_progress,
                     tables_only=args.tables_only, shard=args.shard, device=args.device,
                     train_overrides={"epochs": args.epochs} if args.epochs else {})
    results = run_bench(spec)
    print()
    print(format_tables(results))
    print(f"written to {spec.out / spec.results_stem}.json, .md and .png"
          + ("; `halo bench --tables-only` with the same options writes the whole table" if spec.shard else ""))


def add_commands(sub) -> None:
    r = sub.add_parser("run", help="the main job: collect, VQA, train, evaluate and report on every task")
    r.add_argument("--preset", default="quick", choices=PRESETS)
    r.add_argument("--out", default="runs/quick")
    r.add_argument("--task", action="append", help="only this task (repeatable; default: all five)")
    r.add_argument("--episodes", type=int, default=None, help="demonstrations per task (quick: 10, paper: 50)")
    r.add_argument("--train-minutes", type=float, default=None, help="per policy and task (quick: 3)")
    r.add_argument("--eval-episodes", type=int, default=None, help="per task and policy (quick: 10, paper: 50)")
    r.add_argument("--seed", type=int, default=0)
    r.add_argument("--workers", type=int, default=2)
    r.add_argument("--device", default="auto", help=DEVICE_HELP)
    r.add_argument("--no-progress", action="store_true")
    r.set_defaults(fn=_cmd_run)

    csv = lambda text: [x for x in text.split(",") if x]  # noqa: E731
    b = sub.add_parser("bench", help="the paper's tables: train and evaluate every task x policy x seed")
    b.add_argument("--preset", default="quick", choices=PRESETS)
    b.add_argument("--out", required=True)
    b.add_argument("--tasks", type=csv, default=None, help="comma-separated (default: all five)")
    b.add_argument("--policies", type=csv, default=None,
                   help="comma-separated; NAME:key=value,... sets PolicyConfig fields, e.g. halo:k=4 "
                        "(default: halo,halo_no_vqa,standard_transformer,no_memory,oracle)")
    b.add_argument("--seeds", type=lambda t: [int(x) for x in csv(t)], default=[1], help="comma-separated, e.g. 1,2,3")
    b.add_argument("--conditions", type=csv, default=["clean"],
                   help="comma-separated from clean, spurious, stressed (docs/conditions.md; default clean)")
    b.add_argument("--episodes", type=int, default=None, help="demonstrations per task (default 50)")
    b.add_argument("--train-minutes", type=float, default=None,
                   help="per cell (default: no limit, the preset's epochs decide; quick trains 300)")
    b.add_argument("--epochs", type=int, default=None,
                   help="epochs per cell: equal updates for every policy, whatever the machine's load")
    b.add_argument("--eval-episodes", type=int, default=None, help="per cell (default 50)")
    b.add_argument("--jobs", type=int, default=None, help="cells trained side by side (quick: 2)")
    b.add_argument("--workers", type=int, default=2, help="collection workers")
    b.add_argument("--tables-only", action="store_true",
                   help="write results.json/md/png from the cells done so far (a bench still running, or "
                        "stopped); collect, train and evaluate nothing")
    b.add_argument("--shard", metavar="I/N", default=None,
                   help="run only the I-th of N disjoint shares of the cells (a Slurm array task, a second "
                        "machine on the same --out); then --tables-only writes the whole table")
    b.add_argument("--device", default="auto", help=DEVICE_HELP)
    b.add_argument("--no-progress", action="store_true")
    b.set_defaults(fn=_cmd_bench)
