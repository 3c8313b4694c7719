"""`halo` command line: parses arguments, then calls the library. Errors print one line and exit 2."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from halo_policy import recipe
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
                       vqa_all=args.vqa_all)
    print(f"LeRobotDataset v3 at {s['out']}: {s['episodes']} episodes, {s['frames']} frames at {s['fps']:g} fps, "
          f"videos {', '.join(s['cameras'])}, {s['vqa_pairs']} VQA rows, {s['bytes'] / 2**20:.1f} MiB "
          f"in {s['seconds']:.1f} s")


def _cmd_encode(args) -> None:
    from halo_policy.data.feature_cache import encode_dataset, format_encode_summary
    from halo_policy.models.vision import build_backbone

    _require_dataset(args.data)
    summary = encode_dataset(args.data, build_backbone(args.backbone, args.weights), batch_size=args.batch_size,
                             progress=not args.no_progress)
    print(format_encode_summary(summary))


def _cmd_eval_vqa(args) -> None:
    from halo_policy.eval.vqa import evaluate_vqa, format_vqa_eval

    result = evaluate_vqa(args.run, args.data, args.vqa, progress=not args.no_progress, weights=args.weights,
                          split=args.split)
    print(format_vqa_eval(result))
    out = Path(args.out) if args.out else Path(args.run) / "eval_vqa.json"
    _write_json(out, result)
    print(f"written to {out}")


def _cmd_train(args) -> None:
    from halo_policy.train.loop import TrainSpec, dist_info, train

    _require_dataset(args.data)
    overrides = {k: v for k, v in (("epochs", args.epochs), ("max_minutes", args.max_minutes),
                                   ("batch_size", args.batch_size), ("seed", args.seed),
                                   ("vqa_weight", args.vqa_weight), ("vqa_schedule", args.vqa_schedule),
                                   ("vqa_questions", args.vqa_questions),
                                   ("early_stop_epochs", args.early_stop_epochs), ("lr", args.lr),
                                   ("object_weight", args.object_weight))
                 if v is not None}
    policy_overrides = _parse_options(args.policy_option)
    if args.k is not None:
        policy_overrides["k"] = args.k
    spec = TrainSpec(data=Path(args.data), out=Path(args.out), policy=args.policy, preset=args.preset,
                     backbone=args.backbone, backbone_weights=args.weights, resume=args.resume,
                     progress=not args.no_progress, train_overrides=overrides, policy_overrides=policy_overrides,
                     vqa=None if args.vqa is None else Path(args.vqa))
    result = train(spec)
    if dist_info()[0] == 0:
        _print_table(("run", "policy", "epochs", "steps", "best val l1", "best epoch", "minutes", "stop"),
                     [(args.out, args.policy, str(result["epochs"]), str(result["steps"]),
                       f"{result['best_val_l1']:.4f}", str(result["best_epoch"]),
                       f"{result['train_seconds'] / 60:.1f}", result["stop"])])
        _write_json(Path(args.out) / "train_summary.json", result)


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
    from halo_policy.eval.metrics import format_summary as format_eval
    from halo_policy.eval.runner import evaluate

    _check_eval_out(Path(args.out))  # before the evaluation: a refused --out would lose it
    result = evaluate(args.run, task=args.task, episodes=args.episodes, workers=args.workers, seed=args.seed,
                      video_dir=Path(args.out).with_suffix("") / "videos" if args.video else None,
                      progress=not args.no_progress, weights=args.weights, ensemble=args.ensemble,
                      stress=args.stress, replan=args.replan)
    print(format_eval(result))
    _write_json(args.out, result)
    print(f"written to {args.out}")


def _cmd_vqa(args) -> None:
    from halo_policy.vqa import LLMConfig, VQASpec, format_summary, generate_vqa

    _require_dataset(args.data)
    if (args.out is None) == (args.audit_only is None):
        raise ValueError("halo vqa: give --out FILE (generate) or --audit-only FILE [FILE ...] (audit existing files)")
    if args.audit_only is not None:
        return _audit_vqa(args.audit_only, args.data)
    llm = LLMConfig(model=args.model, judge_model=args.judge_model, base_url=args.base_url,
                    api_key_env=args.api_key_env, max_tokens=args.max_tokens,
                    frames_per_request=args.frames_per_request, context_frames=args.context_frames,
                    concurrency=args.concurrency, max_attempts=args.max_attempts,
                    response_format=args.response_format, cache_dir=Path(args.cache) if args.cache else None,
                    pipeline=args.pipeline, images=args.images, timeout_s=args.timeout)
    spec = VQASpec(data=Path(args.data), out=Path(args.out), backend=args.backend, seed=args.seed,
                   **({} if args.questions_per_episode is None else {"questions_per_episode": args.questions_per_episode}),
                   episodes=args.episodes, workers=args.workers,
                   summary=Path(args.summary) if args.summary else None, llm=llm,
                   perception=args.perception, perception_options=_parse_options(args.perception_option),
                   progress=not args.no_progress)
    summary = generate_vqa(spec)
    print(format_summary(summary))
    print(f"pairs written to {spec.out}, summary to {spec.summary_path}")
    if args.audit:
        _audit_vqa([args.out], args.data)


def _audit_vqa(files: list[str], data: str) -> None:
    """Audit question files against the dataset's ground truth: a table each, JSON + PNG beside each file."""
    from halo_policy.vqa.audit import audit_file, audit_paths, format_audit, write_audit

    for file in files:
        report = audit_file(file, data)
        json_path, png_path = audit_paths(file)
        write_audit(report, json_path, png_path)
        print(format_audit(report))
        print(format_audit(report, "kept"))
        print(f"audit written to {json_path} and {png_path}")


def _int_list(text: str) -> tuple[int, ...]:
    try:
        return tuple(int(x) for x in text.split(",") if x.strip())
    except ValueError:
        raise ValueError(f"expected comma-separated integers such as 1,2,4, got {text!r}") from None


def _show_and_save(result: dict, out: Path, format_fn, plot_fn) -> None:
    """An analysis command's ending: the table printed, the same figures as JSON, the plot beside it."""
    print(format_fn(result))
    _write_json(out, result)
    png = plot_fn(result, out.with_suffix(".png"))
    print(f"written to {out} and {png}")


def _cmd_drift(args) -> None:
    from halo_policy.analysis.drift import drift, format_drift, plot_drift

    result = drift(args.run, task=args.task, data=args.data, episodes=args.episodes, bins=args.bins,
                   weights=args.weights, workers=args.workers, max_steps=args.max_steps,
                   progress=not args.no_progress)
    _show_and_save(result, Path(args.out) if args.out else Path(args.run) / "drift.json", format_drift, plot_drift)


def _cmd_grasps(args) -> None:
    from halo_policy.analysis.grasps import format_grasps, grasp_summary, load_eval, plot_grasps

    summary = grasp_summary(load_eval(args.eval), args.object, source=args.eval)
    _show_and_save(summary, Path(args.out) if args.out else Path(args.eval).with_name("grasps.json"),
                   format_grasps, plot_grasps)


def _cmd_probe(args) -> None:
    from halo_policy.analysis.probe import format_probe, plot_probe, probe

    result = probe(args.data, backbone=args.backbone, weights=args.weights, bins=args.bins, folds=args.folds,
                   progress=not args.no_progress, pixel_reader=tuple(args.pixel_reader or ()),
                   pixel_iters=args.pixel_iters, pixel_shift=args.pixel_shift)
    _show_and_save(result, Path(args.out) if args.out else Path(args.data) / "probe.json", format_probe, plot_probe)


def _cmd_toy(args) -> None:
    from halo_policy.analysis.toy import ToyConfig, format_toy, plot_toy, run_toy

    cfg = ToyConfig(ks=_int_list(args.k), contexts=_int_list(args.context), bits=_int_list(args.bits),
                    steps=args.steps, seed=args.seed)
    result = run_toy(cfg, progress=not args.no_progress, workers=args.workers)
    _show_and_save(result, Path(args.out), format_toy, plot_toy)


def _cmd_explain(args) -> None:
    from halo_policy.analysis.explain import explain

    out = Path(args.out) if args.out else Path(args.run) / "explain" / f"seed_{args.seed}"
    r = explain(args.run, seed=args.seed, task=args.task, out=out, weights=args.weights, views=args.views,
                max_steps=args.max_steps, attribution_steps=args.attribution or (),
                attribution_target=args.target, gradient=args.gradient)
    print(f"{r['task']} seed {r['seed']}: {r['policy']} ({r['attention']}, k={r['k']}) "
          f"{'success' if r['success'] else 'failure'} in {r['steps']} steps, {len(r['queries'])} decisions")
    print("events: " + (", ".join(f"{e['name']} at {e['step']}" for e in r["events"]) or "none"))
    for v in r["views"]:
        q = r["queries"][v["query"]]
        merged = q["layers"][-1]["merged"] if q["layers"] else []
        picked = ", ".join(f"{m['kind']}@{m['step']} ({m['weight']:.2f})" for m in merged[:5])
        print(f"  step {v['step']:>4}: {picked}")
    for a in r["attributions"]:
        top = sorted(range(len(a["frame_share"])), key=lambda i: -a["frame_share"][i])[:4]
        print(f"  Grad-CAM at step {a['step']}: largest shares at steps "
              + ", ".join(f"{i * a['stride']} ({a['frame_share'][i]:.0%})" for i in top)
              + f"; replay equals the closed loop: {a['matches_closed_loop']}")
    print(f"written to {out / 'explain.json'} and {out / 'explain.html'}")


def _cmd_report(args) -> None:
    from halo_policy.analysis.report import build_report, format_report_index

    index = build_report(args.dir, out=args.out)
    print(format_report_index(index))
    if args.check:
        from halo_policy.analysis.browser import render_page

        shot = Path(index["html"]).with_name("report_screenshot.png")
        seen = render_page(index["html"], shot)
        print(f"headless Chromium: {seen['images_loaded']}/{seen['images_total']} images loaded, "
              f"{len(seen['console_errors'])} console errors; screenshot {shot}")
        for err in seen["console_errors"]:
            print(f"  console error: {err}")
        if seen["console_errors"] or seen["images_loaded"] != seen["images_total"]:
            raise ValueError("the report does not render cleanly (see above)")


def _cmd_run(args) -> None:
    """The main job: demonstrations, VQA pairs, HALO and the memoryless control trained and evaluated
    on every task, a report (table, JSON, plot). Rerun the same command to resume."""
    from halo_policy.pipeline import JobSpec, format_report, run_job

    spec = JobSpec(out=Path(args.out), preset=args.preset, tasks=args.task or [], episodes=args.episodes,
                   train_minutes=args.train_minutes, eval_episodes=args.eval_episodes, seed=args.seed,
                   workers=args.workers, progress=not args.no_progress)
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
                     tables_only=args.tables_only, train_overrides={"epochs": args.epochs} if args.epochs else {})
    results = run_bench(spec)
    print()
    print(format_tables(results))
    print(f"written to {spec.out / 'results.json'}, results.md and results.png")


# --- helpers ----------------------------------------------------------------------------------
def _parse_options(items: list[str]) -> dict:
    """`KEY=VALUE` pairs; values parsed as JSON where they can be (numbers, booleans)."""
    from halo_policy.stages import parse_options

    return parse_options(items, "--policy-option")


def _require_dataset(directory: str) -> None:
    if not Path(directory).is_dir():
        raise ValueError(f"dataset directory {directory!r} does not exist")


def _write_json(path, obj) -> None:
    from halo_policy.data.store import write_json

    write_json(path, obj)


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
    ex.add_argument("--fps", type=float, default=None, help="default: dataset.json fps, else 10 (our tasks)")
    ex.add_argument("--crf", type=int, default=18, help="H.264 quality (0 lossless luma, 18 default, 23 smaller)")
    ex.add_argument("--no-progress", action="store_true")
    ex.set_defaults(fn=_cmd_data_export)

    e = sub.add_parser("encode", help="cache the frozen backbone's features of a dataset's frames")
    e.add_argument("--data", required=True)
    e.add_argument("--backbone", default="efficientnet_lite0")
    e.add_argument("--weights", default=None, help="local weights file for timm:/torchvision: backbones")
    e.add_argument("--batch-size", type=int, default=128)
    e.add_argument("--no-progress", action="store_true")
    e.set_defaults(fn=_cmd_encode)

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
    t.add_argument("--object-weight", type=float,
                   help="weight of an auxiliary loss predicting the annotated objects' positions from the hand "
                        "at every query (default 0: none)")
    t.add_argument("--no-progress", action="store_true")
    t.set_defaults(fn=_cmd_train)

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
    ev.add_argument("--video", action="store_true")
    ev.add_argument("--no-progress", action="store_true")
    ev.set_defaults(fn=_cmd_eval)

    q = sub.add_parser("vqa", help="generate and judge question-answer pairs about a dataset's episodes")
    q.add_argument("--data", required=True)
    q.add_argument("--out", default=None, help="question file to write (JSON lines; gzip when it ends in .gz)")
    q.add_argument("--backend", default="offline", choices=("offline", "openai"))
    q.add_argument("--seed", type=int, default=0)
    q.add_argument("--questions-per-episode", type=int, default=None,
                   help="query frames drawn per episode, one question each (offline default: per task, "
                        "900-2000, ~20k-30k kept pairs from 50 demonstrations; openai: 800)")
    q.add_argument("--workers", type=int, default=2, help="offline: episodes generated side by side")
    q.add_argument("--episodes", type=int, default=None, help="only the first N episodes")
    q.add_argument("--summary", default=None, help="summary JSON (default: <out stem>.summary.json)")
    q.add_argument("--model", default="gpt-4o-mini", help="openai: the question writer")
    q.add_argument("--judge-model", default=None, help="openai: the judge (default: --model; the paper used gpt-4o)")
    q.add_argument("--base-url", default=None, help="openai: an OpenAI-compatible server, e.g. http://127.0.0.1:8080/v1")
    q.add_argument("--api-key-env", default="OPENAI_API_KEY", help="openai: environment variable holding the key")
    q.add_argument("--max-tokens", type=int, default=1024)
    q.add_argument("--frames-per-request", type=int, default=8, help="openai: QUERY-FRAME INDEXES per request")
    q.add_argument("--context-frames", type=int, default=None,
                   help="openai: per-frame lines shown, the last N up to the query frames (default: all)")
    q.add_argument("--concurrency", type=int, default=4, help="openai: requests in flight at once")
    q.add_argument("--max-attempts", type=int, default=2, help="openai: tries per request when a reply is malformed")
    q.add_argument("--response-format", default="json_object", choices=("json_object", "json_schema", "none"))
    q.add_argument("--cache", default=None, help="openai: request cache directory (default: .vqa_cache beside --out)")
    q.add_argument("--pipeline", default="stagewise", choices=("stagewise", "single_prompt"),
                   help="openai: the paper's stages, or the baseline: the whole raw trajectory in one prompt")
    q.add_argument("--images", action="store_true", help="single_prompt: also send every frame as an image")
    q.add_argument("--timeout", type=float, default=120.0, help="openai: seconds per request (slow local servers)")
    q.add_argument("--audit", action="store_true",
                   help="then audit the pairs against the ground truth (<out stem>.audit.json and .png)")
    q.add_argument("--audit-only", nargs="+", default=None, metavar="FILE",
                   help="audit existing question files of --data instead of generating")
    q.add_argument("--perception", default=None, metavar="openai|MODULE:CLASS",
                   help="stage 1 plug-in for data without annotations (imported): a vision model or your detector")
    q.add_argument("--perception-option", action="append", metavar="KEY=VALUE",
                   help="constructor option of the perception plug-in (repeatable)")
    q.add_argument("--no-progress", action="store_true", help="openai: no bar over the requests")
    q.set_defaults(fn=_cmd_vqa)

    gr = sub.add_parser("grasps", help="where the hand closed the gripper, from a `halo eval` result")
    gr.add_argument("eval", help="results JSON written by `halo eval`")
    gr.add_argument("--object", required=True, help="the annotated object the closes should pick up, e.g. block")
    gr.add_argument("--out", default=None, help="results JSON (default: grasps.json beside EVAL; the plot beside it)")
    gr.set_defaults(fn=_cmd_grasps)

    dr = sub.add_parser("drift", help="JS divergence of a policy's actions from the expert's, same initial states")
    dr.add_argument("--run", required=True)
    dr.add_argument("--task", default=None, help="defaults to the run's task")
    dr.add_argument("--data", default=None, help="the demonstrations (default: the run's dataset)")
    dr.add_argument("--episodes", type=int, default=10, help="demonstrations to start from (validation ones first)")
    dr.add_argument("--bins", type=int, default=5, help="fixed bins per action dimension over [-1, 1]")
    dr.add_argument("--weights", default="last", choices=("best", "last"))
    dr.add_argument("--workers", type=int, default=1)
    dr.add_argument("--max-steps", type=int, default=None)
    dr.add_argument("--out", default=None, help="results JSON (default: RUN/drift.json; the plot beside it)")
    dr.add_argument("--no-progress", action="store_true")
    dr.set_defaults(fn=_cmd_drift)

    pr = sub.add_parser("probe", help="how well one frame's frozen features tell the hidden state, over the episode")
    pr.add_argument("--data", required=True)
    pr.add_argument("--backbone", default="efficientnet_lite0")
    pr.add_argument("--weights", default=None)
    pr.add_argument("--bins", type=int, default=10, help="points of normalised episode time probed")
    pr.add_argument("--folds", type=int, default=5, help="cross-validation folds over episodes")
    pr.add_argument("--pixel-reader", action="append", metavar="CAMERA/OBJECT",
                    help="also train a conv net on the raw frames to place this object's box, one fifth of the "
                         "episodes held out (repeatable; keys as in the box table, e.g. agentview/cube0)")
    pr.add_argument("--pixel-iters", type=int, default=2000, help="training steps of each --pixel-reader net")
    pr.add_argument("--pixel-shift", type=int, default=0, metavar="PX",
                    help="move each --pixel-reader training image (and its box) by up to PX pixels: new layouts")
    pr.add_argument("--out", default=None, help="results JSON (default: DATA/probe.json; the plot beside it)")
    pr.add_argument("--no-progress", action="store_true")
    pr.set_defaults(fn=_cmd_probe)

    ty = sub.add_parser("toy", help="the k-versus-N retrieval study on synthetic memories")
    ty.add_argument("--k", default="1,2,4,8,16")
    ty.add_argument("--context", default="64,256,1024", help="memory sizes N")
    ty.add_argument("--bits", default="1,2,4,8", help="bits of information the answer needs")
    ty.add_argument("--steps", type=int, default=300, help="updates per cell at most")
    ty.add_argument("--seed", type=int, default=0)
    ty.add_argument("--workers", type=int, default=2, help="cells trained in parallel processes (one per core)")
    ty.add_argument("--out", default="toy/toy.json", help="results JSON (the heat map beside it)")
    ty.add_argument("--no-progress", action="store_true")
    ty.set_defaults(fn=_cmd_toy)

    xp = sub.add_parser("explain", help="retrieval views (and Grad-CAM maps) of one closed-loop episode")
    xp.add_argument("--run", required=True)
    xp.add_argument("--task", default=None, help="defaults to the run's task")
    xp.add_argument("--seed", type=int, required=True)
    xp.add_argument("--out", default=None, help="output folder (default: RUN/explain/seed_S)")
    xp.add_argument("--weights", default="last", choices=("best", "last"))
    xp.add_argument("--views", type=int, default=8, help="decision points shown in detail")
    xp.add_argument("--max-steps", type=int, default=None)
    xp.add_argument("--attribution", type=int, action="append", metavar="STEP",
                    help="Grad-CAM of the history frames for the action at this control step (repeatable)")
    xp.add_argument("--target", default="norm", help="attribution target: norm, or an action dim index")
    xp.add_argument("--gradient", default="hard", choices=("hard", "straight-through"))
    xp.set_defaults(fn=_cmd_explain)

    rp = sub.add_parser("report", help="one static HTML page from a bench, eval or analysis directory")
    rp.add_argument("dir")
    rp.add_argument("--out", default=None, help="HTML file (default: DIR/report.html)")
    rp.add_argument("--check", action="store_true",
                    help="open it in headless Chromium: every image loads, no console errors, a screenshot")
    rp.set_defaults(fn=_cmd_report)

    r = sub.add_parser("run", help="the main job: collect, VQA, train, evaluate and report on every task")
    r.add_argument("--preset", default="quick", choices=PRESETS)
    r.add_argument("--out", default="runs/quick")
    r.add_argument("--task", action="append", help="only this task (repeatable; default: all five)")
    r.add_argument("--episodes", type=int, default=None, help="demonstrations per task (quick: 10, paper: 50)")
    r.add_argument("--train-minutes", type=float, default=None, help="per policy and task (quick: 3)")
    r.add_argument("--eval-episodes", type=int, default=None, help="per task and policy (quick: 10, paper: 50)")
    r.add_argument("--seed", type=int, default=0)
    r.add_argument("--workers", type=int, default=2)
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
                   help="per cell (quick: 10; paper: no limit); with --epochs, 0 trains the epochs whatever the time")
    b.add_argument("--epochs", type=int, default=None,
                   help="epochs per cell: equal updates for every policy, whatever the machine's load")
    b.add_argument("--eval-episodes", type=int, default=None, help="per cell (default 50)")
    b.add_argument("--jobs", type=int, default=None, help="cells trained side by side (quick: 2)")
    b.add_argument("--workers", type=int, default=2, help="collection workers")
    b.add_argument("--tables-only", action="store_true",
                   help="write results.json/md/png from the cells done so far (a bench still running, or "
                        "stopped); collect, train and evaluate nothing")
    b.add_argument("--no-progress", action="store_true")
    b.set_defaults(fn=_cmd_bench)
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        args.fn(args)
    except ValueError as e:  # our clear input errors (DatasetError included): one line, no traceback
        print(f"halo: error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        again = "rerun it with --resume to continue" if args.fn is _cmd_train and not args.resume else \
            "rerun the same command to resume"
        print(f"halo: interrupted; {again}", file=sys.stderr)
        return 130
    return 0


if __name__ == "__main__":
    sys.exit(main())
