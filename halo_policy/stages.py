"""The resumable stages shared by the main job (`halo run`) and the benchmark (`halo bench`).

- `prepare_task`: demonstrations (kept if already collected), the feature caches (clean and
  augmented), and the VQA question file (reused when it covers the same episodes).
- `train_and_evaluate`: one policy on one task and seed. A finished training is skipped, an
  interrupted one resumed; an evaluation with the requested number of episodes is reused.
"""

from __future__ import annotations

import json
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

# the policies trained with the VQA question file (the others imitate only)
VQA_POLICIES = ("halo",)


def fill_from_preset(spec, presets: dict[str, dict]) -> None:
    """Set every field of `spec` that is None from `presets[spec.preset]` (unknown presets raise)."""
    if spec.preset not in presets:
        raise ValueError(f"unknown preset {spec.preset!r}; choose one of {', '.join(presets)}")
    for name, value in presets[spec.preset].items():
        if getattr(spec, name) is None:
            setattr(spec, name, value)


def read_json(path: Path) -> dict | None:
    return json.loads(path.read_text()) if path.is_file() else None


@dataclass
class TaskData:
    data: Path
    questions: Path | None
    demonstrations: dict
    vqa: dict | None


def prepare_task(out: Path, task: str, preset: str, episodes: int, seed: int = 0, workers: int = 2,
                 vqa: bool = True, progress: bool = True, say=print, augment_copies: int = 2,
                 backbone: str = "efficientnet_lite0", spurious: float = 0.0) -> TaskData:
    """OUT/data/TASK (demonstrations and caches) and OUT/vqa/TASK.jsonl.gz (with `vqa`); with
    `spurious` > 0 the spurious training split, in OUT/data/TASK-spurious and OUT/vqa/TASK-spurious."""
    from halo_policy.data.augment import AugmentedBackbone
    from halo_policy.data.collect import CollectionSpec, collect
    from halo_policy.data.feature_cache import build_cache
    from halo_policy.models.vision import build_backbone
    from halo_policy.vqa import VQASpec, generate_vqa

    name = f"{task}-spurious" if spurious else task
    data = out / "data" / name
    say(f"[{name}] demonstrations")
    demos = collect(CollectionSpec(task=task, preset=preset, episodes=episodes, out=data, seed=seed,
                                   workers=workers, spurious=spurious), progress=progress)
    # caches are built here, once, so that policies trained side by side never race to write them
    say(f"[{name}] feature caches")
    model = build_backbone(backbone)
    build_cache(data, model, progress=progress)
    for k in range(augment_copies):
        build_cache(data, AugmentedBackbone(model, k), progress=progress)
    questions, summary = None, None
    if vqa:
        questions = out / "vqa" / f"{name}.jsonl.gz"
        say(f"[{name}] VQA pairs")
        summary = read_json(questions.with_name(f"{name}.summary.json")) if questions.is_file() else None
        if summary is None or summary.get("episodes") != episodes:
            summary = generate_vqa(VQASpec(data=data, out=questions, seed=seed))
    return TaskData(data, questions, demos, summary)


@dataclass
class Cell:
    """One policy, trained on one task's data with one seed, then evaluated under each condition of
    `evaluations` (condition name -> drift stressors, "" for none), each in its own eval file."""

    task: str
    policy: str  # a registered name, or NAME:key=value,... (PolicyConfig overrides, e.g. halo:k=4)
    seed: int
    data: Path
    run_dir: Path
    preset: str = "quick"
    train_minutes: float = 0.0  # 0: no time limit (the epochs decide)
    eval_episodes: int = 50
    questions: Path | None = None
    workers: int = 1
    progress: bool = False
    train_overrides: dict = field(default_factory=dict)
    policy_overrides: dict = field(default_factory=dict)
    evaluations: dict = field(default_factory=lambda: {"clean": ""})
    device: str = "auto"  # training's and evaluation's (train.loop.resolve_device)


def eval_file(condition: str) -> str:
    return "eval.json" if condition in ("clean", "spurious") else f"eval_{condition}.json"


def parse_options(items, what: str) -> dict[str, Any]:
    """`KEY=VALUE` strings -> dict; values parsed as JSON where they can be (numbers, booleans;
    Python's True and False too, which JSON spells in lower case). `what` names the option in the error."""
    out: dict[str, Any] = {}
    for item in items or []:
        key, eq, value = item.partition("=")
        if not eq or not key:
            raise ValueError(f"{what} expects KEY=VALUE, got {item!r}")
        if value in ("True", "False"):  # else the string "False", which is truthy
            out[key] = value == "True"
            continue
        try:
            out[key] = json.loads(value)
        except json.JSONDecodeError:
            out[key] = value
    return out


def parse_policy(spec: str) -> tuple[str, dict[str, Any]]:
    """'halo:k=4,window=12' -> ('halo', {'k': 4, 'window': 12}): a registered policy and PolicyConfig overrides."""
    name, _, options = spec.partition(":")
    return name, parse_options([o for o in options.split(",") if o], f"policy {spec!r}")


def train_and_evaluate(cell: Cell, say=print) -> list[dict[str, Any]]:
    """Train (or resume, or skip) and evaluate (or reuse) one cell; returns one record per evaluation."""
    from halo_policy.data.store import write_json
    from halo_policy.train import checkpoint as ckpt
    from halo_policy.train.loop import TrainSpec, train

    name, options = parse_policy(cell.policy)
    run_dir = Path(cell.run_dir)
    summary = read_json(run_dir / "train_summary.json")
    if summary is None:
        say(f"[{cell.task}] train {cell.policy} (seed {cell.seed})")
        overrides = {"max_minutes": cell.train_minutes} | cell.train_overrides
        summary = train(TrainSpec(data=cell.data, out=run_dir, policy=name, preset=cell.preset,
                                  resume=ckpt.trainer_state_path(run_dir) is not None, progress=cell.progress,
                                  train_overrides=overrides | {"seed": cell.seed},
                                  policy_overrides=cell.policy_overrides | options,
                                  vqa=cell.questions if name in VQA_POLICIES else None, device=cell.device))
        write_json(run_dir / "train_summary.json", summary)
    return [_evaluated(cell, summary, condition, stress, say) for condition, stress in cell.evaluations.items()]


def _evaluated(cell: Cell, summary: dict, condition: str, stress: str, say) -> dict[str, Any]:
    from halo_policy.data.store import write_json
    from halo_policy.eval.runner import evaluate

    path = Path(cell.run_dir) / eval_file(condition)
    evaluation = read_json(path)
    if evaluation is None or evaluation.get("num_episodes") != cell.eval_episodes:
        say(f"[{cell.task}] evaluate {cell.policy} (seed {cell.seed}, {condition})")
        t0 = time.perf_counter()
        evaluation = evaluate(cell.run_dir, episodes=cell.eval_episodes, workers=cell.workers,
                              progress=cell.progress, stress=stress, device=cell.device)
        evaluation["eval_seconds"] = time.perf_counter() - t0
        write_json(path, evaluation)
    return {
        "task": cell.task, "policy": cell.policy, "seed": cell.seed, "condition": condition,
        "success_rate": evaluation["success_rate"], "ci95": evaluation["ci95"],
        "successes": evaluation["successes"], "episodes": evaluation["num_episodes"],
        "decision_accuracy": evaluation["decision_accuracy"], "decisions": evaluation["decisions"],
        "memory_failure_rate": evaluation.get("memory_failure_rate"),
        "manipulation_failure_rate": evaluation.get("manipulation_failure_rate"),
        "mean_latency_ms": evaluation["mean_latency_ms"],
        "best_val_l1": summary["best_val_l1"], "epochs": summary["epochs"],
        "train_minutes": summary["train_seconds"] / 60, "eval_seconds": evaluation.get("eval_seconds", evaluation["wall_s"]),
    }
