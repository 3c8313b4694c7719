"""`halo envs`, `halo collect`, `halo data info|validate|import|export`, `halo encode`: tasks and datasets."""

from __future__ import annotations

import sys
from pathlib import Path

from halo_policy import recipe
from halo_policy.cli.common import _print_table, _require_dataset, _write_json
from halo_policy.presets import NAMES as PRESETS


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
                          seed=args.seed, workers=args.workers, video=args.video, image_size=args.image_size,
                          frame_every=args.frame_every, spurious=args.spurious, corrections=args.corrections)
    summary = collect(spec, progress=not args.no_progress)
    print(f"{args.task}: {summary['episodes']} episodes in {args.out} "
          f"({summary['collected_now']} collected now, {summary['resumed_from']} already there)")
    print(f"expert_success_rate    {summary['expert_success_rate']:.3f}")
    print(f"reactive_success_rate  {summary['reactive_success_rate']:.3f}  (the expert guessing instead of remembering)")
    if "spurious_agreement" in summary:
        agree = summary["spurious_agreement"]
        print(f"spurious_agreement     {'n/a' if agree is None else format(agree, '.3f')}  "
              f"(episodes whose spurious cue agrees with the hidden variable; asked for {args.spurious})")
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


def _parse_camera_map(items: list[str] | None) -> dict[str, str] | None:
    """`--cameras OURS=SOURCE_KEY` pairs (repeatable, or comma-separated)."""
    if not items:
        return None
    out = {}
    for item in (x for group in items for x in group.split(",") if x):
        ours, sep, key = item.partition("=")
        if not sep or not ours or not key:
            raise ValueError(f"--cameras expects OUR_NAME=SOURCE_KEY (e.g. agentview=observation.images.front), "
                             f"got {item!r}")
        out[ours] = key
    return out


def _cmd_data_import(args) -> None:
    from halo_policy.data.importers import ImportSpec, run_import

    spec = ImportSpec(source_format=args.source_format, src=Path(args.src), out=Path(args.out),
                      cameras=_parse_camera_map(args.cameras),
                      state_keys=[k for g in args.state_keys for k in g.split(",") if k] if args.state_keys else None,
                      action_key=args.action_key, instruction=args.instruction, task=args.task, fps=args.fps,
                      image_size=args.image_size, frame_every=args.frame_every, episodes=args.episodes,
                      progress=not args.no_progress)
    s = run_import(spec)
    print(f"{s['format']} -> {s['out']}: {s['episodes']} episodes ({s['imported_now']} imported now, "
          f"{s['already_there']} already there) in {s['seconds']:.1f} s")
    print(f"task {s['task']!r}, cameras {', '.join(s['cameras'])} at {s['image_size']} px, proprio {s['proprio_dim']}, "
          f"action {s['action_dim']}, {s['fps']:g} Hz, frames every {s['frame_every']} step(s)")
    for note in s["notes"]:
        print(f"note: {note}")
    print(f"train on it: halo train --data {s['out']} --out RUN  (proprio and action sizes are read from the data)")


def _cmd_data_export(args) -> None:
    from halo_policy.data.export_lerobot import export_lerobot

    _require_dataset(args.dir)
    s = export_lerobot(args.dir, args.out, vqa=args.vqa, fps=args.fps, crf=args.crf, progress=not args.no_progress,
                       vqa_all=args.vqa_all, include_failed=args.include_failed, robot_type=args.robot_type)
    print(f"LeRobotDataset v3 at {s['out']}: {s['episodes']} episodes, {s['frames']} frames at {s['fps']:g} fps, "
          f"videos {', '.join(s['cameras'])}, {s['vqa_pairs']} VQA rows, {s['bytes'] / 2**20:.1f} MiB "
          f"in {s['seconds']:.1f} s")


def _cmd_encode(args) -> None:
    from halo_policy.data.feature_cache import encode_dataset, format_encode_summary
    from halo_policy.models.vision import build_backbone
    from halo_policy.train.loop import resolve_device

    _require_dataset(args.data)
    backbone = build_backbone(args.backbone, args.weights)
    device = resolve_device(args.device)
    if device.type != "cpu":
        backbone.to(device)
    summary = encode_dataset(args.data, backbone, batch_size=args.batch_size, progress=not args.no_progress)
    print(format_encode_summary(summary))


def add_commands(sub) -> None:
    sub.add_parser("envs", help="list the registered memory tasks").set_defaults(fn=_cmd_envs)

    c = sub.add_parser("collect", help="record scripted-expert demonstrations")
    c.add_argument("--task", required=True)
    c.add_argument("--episodes", type=int, required=True)
    c.add_argument("--preset", default="quick", choices=PRESETS)
    c.add_argument("--out", required=True)
    c.add_argument("--seed", type=int, default=0)
    c.add_argument("--workers", type=int, default=1)
    c.add_argument("--image-size", type=int, default=64, choices=(64, 96))
    c.add_argument("--spurious", type=float, nargs="?", const=0.9, default=0.0, metavar="P",
                   help="training split with a spurious cue agreeing with the hidden variable with probability "
                        "P (0.9 when given alone; docs/conditions.md)")
    c.add_argument("--frame-every", type=int, default=recipe.FRAME_EVERY,
                   help="keep frames every N steps (default 1, the recipe: it also trains queries between "
                        "strides; 8, the memory stride, records 8x less)")
    c.add_argument("--corrections", type=float, default=recipe.CORRECTIONS, metavar="METRES",
                   help="every grasp and release first heads for a point up to this far off its target, "
                        "then corrects (default 0.04, the recipe; 0: none)")
    c.add_argument("--video", action="store_true", help="also write an MP4 of both cameras per episode")
    c.add_argument("--no-progress", action="store_true")
    c.set_defaults(fn=_cmd_collect)

    d = sub.add_parser("data", help="inspect, import, export data").add_subparsers(dest="data_command", required=True)
    i = d.add_parser("info", help="print the dataset's summary")
    i.add_argument("dir")
    i.add_argument("--json", help="also write the summary to this JSON file")
    i.set_defaults(fn=_cmd_data_info)
    v = d.add_parser("validate", help="report truncated or corrupted episode files by name")
    v.add_argument("dir")
    v.add_argument("--deep", action="store_true", help="also decompress every array")
    v.set_defaults(fn=_cmd_data_validate)
    im = d.add_parser("import", help="convert a LeRobot v3 or robomimic dataset into this format")
    im.add_argument("src", help="LeRobot dataset directory, or robomimic .hdf5 file")
    im.add_argument("--from", dest="source_format", required=True, choices=("lerobot", "robomimic"))
    im.add_argument("--out", required=True)
    im.add_argument("--cameras", action="append", metavar="OURS=KEY",
                    help="camera mapping, e.g. agentview=observation.images.front (repeatable; default: by name)")
    im.add_argument("--state-keys", action="append", metavar="KEY[,KEY]",
                    help="keys concatenated into proprio (lerobot: observation.state; robomimic: eef pos, quat, gripper)")
    im.add_argument("--action-key", default=None, help="lerobot: action; robomimic: actions")
    im.add_argument("--instruction", default=None, help="instruction text for every episode (default: the source's)")
    im.add_argument("--task", default=None, help="task id recorded (default: <format>:<source name>)")
    im.add_argument("--fps", type=float, default=None,
                    help="robomimic: control rate (default: env_kwargs.control_freq or 20); lerobot: a divisor of "
                         "the source fps (keeps every k-th step)")
    im.add_argument("--image-size", type=int, default=None, help="centre-crop and resize frames to N x N")
    im.add_argument("--frame-every", type=int, default=1, help="keep frames every N steps (a divisor of 8)")
    im.add_argument("--episodes", type=int, default=None, help="only the first N episodes")
    im.add_argument("--no-progress", action="store_true")
    im.set_defaults(fn=_cmd_data_import)
    ex = d.add_parser("export", help="write a dataset as a LeRobotDataset v3 directory (VQA pairs alongside)")
    ex.add_argument("dir")
    ex.add_argument("--to", required=True, choices=("lerobot",))
    ex.add_argument("--out", required=True, help="output directory (must not exist)")
    ex.add_argument("--vqa", default=None, help="question file of this dataset (default: DIR/vqa.jsonl.gz if present)")
    ex.add_argument("--vqa-all", action="store_true", help="also export the pairs the judge filtered out")
    ex.add_argument("--include-failed", action="store_true",
                    help="also export the failed episodes (flagged in the success column); default: successful only")
    ex.add_argument("--robot-type", default=None, help="info.json robot_type (default: the source's, or "
                                                       "halo_sim_gripper for our simulator's recordings)")
    ex.add_argument("--fps", type=float, default=None, help="default: dataset.json fps, else 10 (our tasks)")
    ex.add_argument("--crf", type=int, default=18, help="H.264 quality (0 lossless luma, 18 default, 23 smaller)")
    ex.add_argument("--no-progress", action="store_true")
    ex.set_defaults(fn=_cmd_data_export)

    e = sub.add_parser("encode", help="cache the frozen backbone's features of a dataset's frames")
    e.add_argument("--data", required=True)
    e.add_argument("--backbone", default="efficientnet_lite0")
    e.add_argument("--weights", default=None, help="local weights file for timm:/torchvision: backbones")
    e.add_argument("--batch-size", type=int, default=128)
    e.add_argument("--device", default="auto", help="auto (a CUDA GPU when present), cpu, cuda or cuda:N")
    e.add_argument("--no-progress", action="store_true")
    e.set_defaults(fn=_cmd_encode)
