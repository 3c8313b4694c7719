"""`halo train`, `halo eval`, `halo eval-vqa`: a policy trained on a dataset, and evaluated."""

from __future__ import annotations

import json
from pathlib import Path

from halo_policy.cli.common import _parse_options, _print_table, _require_dataset, _write_json
from halo_policy.presets import NAMES as PRESETS


def cmd_train(args) -> None:
    from halo_policy.train.loop import TrainSpec, dist_info, train

    _require_dataset(args.data)
    overrides = {k: v for k, v in (("epochs", args.epochs), ("max_minutes", args.max_minutes),
                                   ("batch_size", args.batch_size), ("seed", args.seed),
                                   ("vqa_weight", args.vqa_weight), ("vqa_schedule", args.vqa_schedule),
                                   ("vqa_questions", args.vqa_questions),
                                   ("early_stop_epochs", args.early_stop_epochs), ("lr", args.lr))
                 if v is not None}
    policy_overrides = _parse_options(args.policy_option)
    if args.k is not None:
        policy_overrides["k"] = args.k
    spec = TrainSpec(data=Path(args.data), out=Path(args.out), policy=args.policy, preset=args.preset,
                     backbone=args.backbone, backbone_weights=args.weights, resume=args.resume,
                     progress=not args.no_progress, train_overrides=overrides, policy_overrides=policy_overrides,
                     vqa=None if args.vqa is None else Path(args.vqa), device=args.device)
    result = train(spec)
    if dist_info()[0] == 0:
        _print_table(("run", "policy", "epochs", "steps", "best val l1", "best epoch", "minutes", "stop"),
                     [(args.out, args.policy, str(result["epochs"]), str(result["steps"]),
                       f"{result['best_val_l1']:.4f}", str(result["best_epoch"]),
                       f"{result['train_seconds'] / 60:.1f}", result["stop"])])
        _write_json(Path(args.out) / "train_summary.json", result)
    import torch.distributed as dist

    if dist.is_initialized():  # under torchrun: leave together and close the group, or a rank that exits
        dist.barrier()  # while gloo's threads still run aborts ("terminate called without an active exception")
        dist.destroy_process_group()


def _check_eval_out(out: Path) -> None:
    """`halo eval --out` writes a new file or replaces an earlier evaluation, nothing else (not a run's
    config.json, not a directory)."""
    if out.is_dir():
        raise ValueError(f"--out {out} is a directory; give the results JSON's file name, e.g. {out / 'eval.json'}")
    if out.exists():
        try:
            earlier = json.loads(out.read_text())
        except (OSError, UnicodeDecodeError, json.JSONDecodeError):
            earlier = None
        if not (isinstance(earlier, dict) and "success_rate" in earlier and "episodes" in earlier):
            raise ValueError(f"--out {out} exists and is not an evaluation written by `halo eval`; "
                             "choose a new file")


def _cmd_eval(args) -> None:
    from halo_policy.data.lock import locked
    from halo_policy.eval.metrics import format_summary as format_eval
    from halo_policy.eval.runner import evaluate

    _check_eval_out(Path(args.out))  # before the evaluation: a refused --out would lose it
    with locked(Path(args.out).parent, "halo eval"):
        result = evaluate(args.run, task=args.task, episodes=args.episodes, workers=args.workers, seed=args.seed,
                          video_dir=Path(args.out).with_suffix("") / "videos" if args.video else None,
                          progress=not args.no_progress, weights=args.weights, ensemble=args.ensemble,
                          stress=args.stress, replan=args.replan, device=args.device)
        print(format_eval(result))
        _write_json(args.out, result)
    print(f"written to {args.out}")


def _cmd_eval_vqa(args) -> None:
    from halo_policy.eval.vqa import evaluate_vqa, format_vqa_eval

    result = evaluate_vqa(args.run, args.data, args.vqa, progress=not args.no_progress, weights=args.weights,
                          split=args.split)
    print(format_vqa_eval(result))
    out = Path(args.out) if args.out else Path(args.run) / "eval_vqa.json"
    _write_json(out, result)
    print(f"written to {out}")


def add_commands(sub) -> None:
    t = sub.add_parser("train", help="train a policy on a dataset's feature cache")
    t.add_argument("--data", required=True)
    t.add_argument("--policy", default="halo")
    t.add_argument("--preset", default="quick", choices=PRESETS)
    t.add_argument("--out", required=True)
    t.add_argument("--resume", action="store_true", help="continue the run in --out where it stopped, with its saved "
                   "settings (--max-minutes may raise its time budget; other settings given are named in a "
                   "warning and ignored)")
    t.add_argument("--epochs", type=int)
    t.add_argument("--max-minutes", type=float)
    t.add_argument("--batch-size", type=int)
    t.add_argument("--lr", type=float, help="peak learning rate of AdamW (after the warm-up)")
    t.add_argument("--early-stop-epochs", type=int,
                   help="stop after this many epochs without a better validation; 0: never (the quick preset's)")
    t.add_argument("--seed", type=int)
    t.add_argument("--k", type=int, help="top-k of the retrieval layers (halo)")
    t.add_argument("--policy-option", action="append", metavar="KEY=VALUE",
                   help="override a PolicyConfig field, e.g. d_model=64 (repeatable)")
    t.add_argument("--backbone", default="efficientnet_lite0")
    t.add_argument("--weights", default=None)
    t.add_argument("--vqa", default=None, help="question file from `halo vqa`: co-train the text head")
    t.add_argument("--vqa-weight", type=float, help="lambda of L_IL + lambda * L_VQA (0: HALO w/o VQA)")
    t.add_argument("--vqa-questions", type=int,
                   help="questions per episode in a batch, next to its action queries (default 8)")
    t.add_argument("--vqa-schedule", choices=("cotrain", "pretrain"),
                   help="cotrain (mixed batches, default) or pretrain: VQA alone first, then imitation")
    t.add_argument("--device", default="auto",
                   help="auto (a CUDA GPU when present, bf16 autocast), cpu, cuda or cuda:N; under torchrun "
                        "each rank takes cuda:LOCAL_RANK")
    t.add_argument("--no-progress", action="store_true")
    t.set_defaults(fn=cmd_train)

    ev_q = sub.add_parser("eval-vqa", help="answer accuracy of a co-trained run on held-out episodes")
    ev_q.add_argument("--run", required=True)
    ev_q.add_argument("--data", default=None, help="defaults to the run's dataset (its validation episodes)")
    ev_q.add_argument("--vqa", default=None, help="defaults to the run's question file")
    ev_q.add_argument("--out", default=None, help="results JSON (default: RUN/eval_vqa.json)")
    ev_q.add_argument("--weights", default="last", choices=("best", "last"))
    ev_q.add_argument("--split", default="val", choices=("val", "train"),
                      help="with the run's own dataset: its validation episodes (default) or its training "
                           "episodes, to see how much is memorised")
    ev_q.add_argument("--no-progress", action="store_true")
    ev_q.set_defaults(fn=_cmd_eval_vqa)

    ev = sub.add_parser("eval", help="closed-loop evaluation of a trained run")
    ev.add_argument("--run", required=True)
    ev.add_argument("--task", default=None, help="defaults to the run's task")
    ev.add_argument("--episodes", type=int, default=50)
    ev.add_argument("--workers", type=int, default=1)
    ev.add_argument("--seed", type=int, default=None,
                    help="episode i uses seed SEED + i (default 1000000, disjoint from collection's seeds)")
    ev.add_argument("--out", required=True, help="results JSON")
    ev.add_argument("--weights", default="last", choices=("best", "last"),
                    help="the last epoch's weights (default) or the best validation l1's")
    ev.add_argument("--ensemble", type=float, default=None, metavar="DECAY",
                    help="blend the overlapping action chunks, weight exp(-DECAY * age in queries)")
    ev.add_argument("--replan", type=int, default=None, metavar="STEPS",
                    help="query the policy every STEPS control steps, a divisor of the memory stride "
                         "(default: 4, the recipe, for runs trained on frames every 1, 2 or 4 steps; else "
                         "the stride, 8); the memory still takes an entry every stride")
    ev.add_argument("--stress", default="", metavar="NAME=VALUE,...",
                    help="drift stressors: action_noise, push_prob, push_speed, obs_noise, lighting "
                         "(docs/conditions.md), e.g. action_noise=0.1,push_prob=0.01")
    ev.add_argument("--device", default="cpu",
                    help="cpu (default: the closed loop queries one step at a time), auto, cuda or cuda:N; on a GPU "
                         "the episodes run in one process")
    ev.add_argument("--video", action="store_true")
    ev.add_argument("--no-progress", action="store_true")
    ev.set_defaults(fn=_cmd_eval)
