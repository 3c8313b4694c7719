"""`halo vqa`: question-answer pairs about a dataset's episodes, generated, judged and audited."""

from __future__ import annotations

from pathlib import Path

from halo_policy.cli.common import _parse_options, _require_dataset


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


def add_commands(sub) -> None:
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
                   help="stage 1 plug-in for data without annotations (imported): a vision model or your detector "
                        "(MODULE:CLASS or FILE.py:CLASS imports and runs that code: name only code you trust)")
    q.add_argument("--perception-option", action="append", metavar="KEY=VALUE",
                   help="constructor option of the perception plug-in (repeatable)")
    q.add_argument("--no-progress", action="store_true", help="openai: no bar over the requests")
    q.set_defaults(fn=_cmd_vqa)
