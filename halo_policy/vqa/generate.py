"""`halo vqa`: describe every episode, synthesise and judge pairs, write the question file and a summary."""

from __future__ import annotations

import random
import time
from collections import Counter
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

from halo_policy.data.store import DatasetError, DatasetStore, open_episode, write_json
from halo_policy.data.lock import holds
from halo_policy.vqa.describe import Describer, EpisodeDescription, number_by_place
from halo_policy.vqa.io import (
    VQAError, VQARecord, dataset_fingerprint, dataset_mismatch, read_header, write_vqa,
)
from halo_policy.vqa.judge import judge_pair, judge_question_priors
from halo_policy.vqa.offline import synthesize
from halo_policy.vqa.openai_backend import LLMConfig, OpenAIBackend
from halo_policy.vqa.tasks import TaskProfile, profile_for

BACKENDS = ("offline", "openai")
# openai backend: query frames per episode (one request each per frame batch); the offline backend's
# default is per task (TaskProfile.offline_draws)
QUESTIONS_PER_EPISODE = 800


@dataclass
class VQASpec:
    data: Path
    out: Path
    backend: str = "offline"
    seed: int = 0
    questions_per_episode: int | None = None  # None: the task's offline_draws, or QUESTIONS_PER_EPISODE (openai)
    episodes: int | None = None  # only the first N episodes (quick tries); None: all
    summary: Path | None = None  # default: next to ``out``, named <out stem>.summary.json
    llm: LLMConfig = field(default_factory=LLMConfig)
    # stage (i) on data without privileged annotations (imported): "openai" or "module:Class" (vqa/perception.py)
    perception: str | None = None
    perception_options: dict[str, Any] = field(default_factory=dict)
    workers: int = 2  # offline backend: episodes synthesised and judged side by side
    progress: bool = True  # openai backend: a bar over the requests (the offline one takes seconds)

    def __post_init__(self):
        self.data, self.out = Path(self.data), Path(self.out)
        if self.backend not in BACKENDS:
            raise ValueError(f"backend must be one of {', '.join(BACKENDS)}, got {self.backend!r}")
        if self.questions_per_episode is not None and self.questions_per_episode < 1:
            raise ValueError(f"--questions-per-episode must be >= 1, got {self.questions_per_episode}")
        if self.episodes is not None and self.episodes < 1:
            raise ValueError(f"--episodes must be >= 1, got {self.episodes}")

    @property
    def summary_path(self) -> Path:
        if self.summary is not None:
            return Path(self.summary)
        name = self.out.name.removesuffix(".gz").removesuffix(".jsonl")
        return self.out.with_name(name + ".summary.json")

    @property
    def cache_dir(self) -> Path:
        return self.llm.cache_dir or self.out.with_name(".vqa_cache")


def _refuse_foreign_output(spec: VQASpec, fingerprint: dict[str, Any]) -> None:
    """Never overwrite something that is not a question file of this dataset."""
    if not spec.out.exists():
        return
    try:
        header = read_header(spec.out)
    except VQAError as exc:
        raise VQAError(f"{spec.out} exists and is not a question file; refusing to overwrite it") from exc
    why = dataset_mismatch(header, spec.data, fingerprint)
    if why:
        raise VQAError(f"refusing to overwrite {spec.out}: {why}; choose another --out or delete it")


def describe_dataset(data: Path, describer: Describer, episodes: int | None = None) -> list[EpisodeDescription]:
    store = DatasetStore(data)
    descs = []
    for index, path in list(zip(store.existing_indices(), store.episode_paths()))[:episodes]:
        with open_episode(path) as ep:
            descs.append(describer.describe(ep, index))
    tasks = {d.task for d in descs}
    if len(tasks) > 1:
        raise DatasetError(f"{data} mixes tasks {sorted(tasks)}; one question file is made per task")
    return descs


def _episode_records(desc: EpisodeDescription, profile: TaskProfile, questions_per_episode: int,
                     seed: int) -> list[VQARecord]:
    rng = random.Random(f"halo-vqa:{seed}:{desc.episode}")  # str seeds hash the same in every process
    records = []
    for p in synthesize(desc, profile, questions_per_episode, rng):
        j = judge_pair(desc, profile, p.question, p.query_frame, p.answer)
        records.append(VQARecord(
            episode=desc.episode, query_frame=p.query_frame, query_step=int(desc.frame_steps[p.query_frame]),
            camera=p.question.camera, family=p.question.family, question=p.text, answer=p.answer,
            answer_type=p.question.answer_type, value=p.value, score=j.score, kept=j.kept, reason=j.reason,
            spec=p.question.spec()))
    return records


def offline_records(descs: list[EpisodeDescription], profile: TaskProfile, questions_per_episode: int,
                    seed: int, workers: int = 1) -> list[VQARecord]:
    """Synthesis and judging per episode, `workers` episodes at a time (each seeded by its episode
    alone, so the records do not depend on `workers`)."""
    args = [(d, profile, questions_per_episode, seed) for d in descs]
    if workers <= 1 or len(descs) < 2:
        return [r for a in args for r in _episode_records(*a)]
    from halo_policy.workers import process_pool

    with process_pool(min(workers, len(descs)), start="fork") as pool:
        return [r for part in pool.map(_episode_records, *zip(*args), chunksize=4) for r in part]


def summarize(records: list[VQARecord]) -> dict[str, Any]:
    def counts(rs):
        n, k = len(rs), sum(r.kept for r in rs)
        return {"generated": n, "kept": k, "filtered_share": round(1 - k / n, 4) if n else 0.0}

    families = sorted({r.family for r in records})
    return {**counts(records),
            "per_family": {f: counts([r for r in records if r.family == f]) for f in families},
            "scores": dict(sorted(Counter(str(r.score) for r in records).items())),
            "kept_per_episode": round(sum(r.kept for r in records) / max(1, len({r.episode for r in records})), 1)}


@holds(lambda spec, *a, **k: Path(spec.out).parent, "halo vqa")
def generate_vqa(spec: VQASpec, describer: Describer | None = None) -> dict[str, Any]:
    """Run the three stages on ``spec.data``; write ``spec.out`` and the summary JSON; return the summary."""
    start = time.perf_counter()
    fingerprint = dataset_fingerprint(spec.data)
    _refuse_foreign_output(spec, fingerprint)
    if describer is None:
        from halo_policy.vqa.perception import resolve_describer

        describer = resolve_describer(spec.data, spec.perception, spec.perception_options, {
            "model": spec.llm.model, "base_url": spec.llm.base_url, "api_key_env": spec.llm.api_key_env,
            "cache_dir": spec.cache_dir / "perception"})
    descs = describe_dataset(spec.data, describer, spec.episodes)
    task = descs[0].task
    profile = profile_for(task)
    descs = [number_by_place(d, profile.numbered_by_place) for d in descs]
    if spec.questions_per_episode is None:
        spec = replace(spec, questions_per_episode=profile.offline_draws if spec.backend == "offline"
                       else QUESTIONS_PER_EPISODE)
    backend_info: dict[str, Any] = {}
    if spec.backend == "offline":
        records = offline_records(descs, profile, spec.questions_per_episode, spec.seed, spec.workers)
    else:
        backend = OpenAIBackend(spec.llm, spec.cache_dir, data=spec.data)
        records = backend.run(descs, profile, spec.questions_per_episode, spec.seed, progress=spec.progress)
        backend_info = backend.summary()
    judge_question_priors(records)
    header = {
        "dataset": {"path": str(spec.data.resolve()), "fingerprint": fingerprint},
        "task": task, "backend": spec.backend, "seed": spec.seed,
        "questions_per_episode": spec.questions_per_episode, "episodes": len(descs),
        "describer": describer.config(), "numbered_by_place": list(profile.numbered_by_place),
        **({"llm": spec.llm.header()} if spec.backend == "openai" else {}),
    }
    write_vqa(spec.out, header, records)
    seconds = time.perf_counter() - start
    summary = {"task": task, "backend": spec.backend, "out": str(spec.out), "episodes": len(descs),
               **summarize(records), "seconds": round(seconds, 3),
               "kept_per_second": round(sum(r.kept for r in records) / seconds, 1), **backend_info}
    write_json(spec.summary_path, summary)
    return summary


def format_summary(summary: dict[str, Any]) -> str:
    rows = [(fam, str(c["generated"]), str(c["kept"]), f"{c['filtered_share']:.1%}")
            for fam, c in summary["per_family"].items()]
    rows.append(("all", str(summary["generated"]), str(summary["kept"]), f"{summary['filtered_share']:.1%}"))
    header = ("family", "generated", "kept", "filtered")
    widths = [max(len(x) for x in col) for col in zip(header, *rows)]
    lines = [f"{summary['task']}: {summary['episodes']} episodes, backend {summary['backend']}, "
             f"{summary['seconds']:.1f} s ({summary['kept_per_second']:.0f} kept pairs/s)"]
    lines += ["  ".join(f"{c:<{w}}" for c, w in zip(r, widths)).rstrip() for r in (header, *rows)]
    lines.insert(2, "-" * len(lines[1]))
    if "requests" in summary:
        lines.append(f"requests sent {summary['requests']}, cache hits {summary['cache_hits']}, tokens sent "
                     f"{summary['prompt_tokens']} prompt + {summary['completion_tokens']} completion, malformed "
                     f"replies skipped {summary['malformed_replies']}")
    return "\n".join(lines)
