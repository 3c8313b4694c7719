"""The main job (`halo run`): for every task, collect demonstrations, generate VQA pairs, train HALO
(co-trained on the pairs) and the memoryless control, evaluate both in closed loop, and report.

Every stage is resumable: demonstrations already collected are kept, a question file or an
evaluation that exists is reused, a finished training run is skipped and an interrupted one resumed.
A rerun of the same command after a kill therefore continues where it stopped.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from halo_policy import presets
from halo_policy.data.lock import holds

POLICIES = ("halo", "no_memory")


@dataclass
class JobSpec:
    out: Path
    preset: str = "quick"
    tasks: list[str] = field(default_factory=list)  # empty: every registered task
    episodes: int | None = None
    train_minutes: float | None = None
    eval_episodes: int | None = None
    seed: int = 0
    workers: int = 2
    progress: bool = True
    device: str = "auto"  # training's and evaluation's: auto (a CUDA GPU when present), cpu, cuda, cuda:N
    train_overrides: dict = field(default_factory=dict)  # TrainConfig fields (tests: tiny runs)
    policy_overrides: dict = field(default_factory=dict)  # PolicyConfig fields

    def __post_init__(self):
        from halo_policy.stages import fill_from_preset

        fill_from_preset(self, presets.JOB)
        self.out = Path(self.out)


def run_task(spec: JobSpec, task: str, say=print) -> dict[str, Any]:
    from halo_policy.stages import Cell, prepare_task, train_and_evaluate

    prepared = prepare_task(spec.out, task, spec.preset, spec.episodes, seed=spec.seed, workers=spec.workers,
                            progress=spec.progress, say=say,
                            augment_copies=spec.train_overrides.get("augment_copies", 2))
    result = {"demonstrations": prepared.demonstrations,
              "vqa": {k: prepared.vqa.get(k) for k in ("generated", "kept", "filtered_share")}, "policies": {}}
    for policy in POLICIES:
        record = train_and_evaluate(Cell(
            task=task, policy=policy, seed=0, data=prepared.data, run_dir=spec.out / "runs" / task / policy,
            preset=spec.preset, train_minutes=spec.train_minutes, eval_episodes=spec.eval_episodes,
            questions=prepared.questions, workers=spec.workers, progress=spec.progress,
            train_overrides=spec.train_overrides, policy_overrides=spec.policy_overrides, device=spec.device),
            say=say)[0]
        result["policies"][policy] = {k: record[k] for k in (
            "best_val_l1", "train_minutes", "success_rate", "ci95", "decision_accuracy", "mean_latency_ms",
            "memory_failure_rate", "manipulation_failure_rate")}
    return result


@holds(lambda spec, *a, **k: spec.out, "halo run")
def run_job(spec: JobSpec, say=print) -> dict[str, Any]:
    """Run (or resume) the whole job; writes OUT/report.json and OUT/report.png, returns the report."""
    from halo_policy.envs import get_spec, task_ids
    from halo_policy.suite import REMOVED_TASKS
    from halo_policy.data.store import write_json

    tasks = spec.tasks or task_ids()
    for t in tasks:
        if t in REMOVED_TASKS:
            get_spec(t)  # raises, naming the v1 successor
    unknown = sorted(set(tasks) - set(task_ids()))
    if unknown:
        raise ValueError(f"unknown task(s) {unknown}; known: {', '.join(task_ids())}")
    report = {"preset": spec.preset, "episodes": spec.episodes, "eval_episodes": spec.eval_episodes,
              "tasks": {t: run_task(spec, t, say) for t in tasks}}
    write_json(spec.out / "report.json", report)
    plot_report(report, spec.out / "report.png")
    return report


def format_report(report: dict[str, Any]) -> str:
    head = ("task", "expert", "VQA kept", *(f"{p} success" for p in POLICIES), *(f"{p} decision" for p in POLICIES))
    rows = []
    for task, r in report["tasks"].items():
        pol = r["policies"]
        fmt = lambda x: "n/a" if x is None else f"{x:.2f}"  # noqa: E731
        rows.append((task, fmt(r["demonstrations"]["expert_success_rate"]), str(r["vqa"]["kept"]),
                     *(fmt(pol[p]["success_rate"]) for p in POLICIES),
                     *(fmt(pol[p]["decision_accuracy"]) for p in POLICIES)))
    widths = [max(len(str(x)) for x in col) for col in zip(head, *rows)]
    lines = ["  ".join(f"{c:<{w}}" for c, w in zip(r, widths)) for r in (head, *rows)]
    lines.insert(1, "-" * len(lines[0]))
    return "\n".join(lines)


def plot_report(report: dict[str, Any], path: Path) -> Path:
    """Success rate per task and policy with the 95% Wilson interval, as a bar chart."""
    import numpy as np

    from halo_policy.plotting import pyplot, save_figure

    plt = pyplot()
    tasks = list(report["tasks"])
    x = np.arange(len(tasks))
    fig, ax = plt.subplots(figsize=(max(6.0, 1.8 * len(tasks) + 2), 3.8))
    width = 0.8 / len(POLICIES)
    for i, p in enumerate(POLICIES):
        rates = [report["tasks"][t]["policies"][p]["success_rate"] for t in tasks]
        lo = [r - report["tasks"][t]["policies"][p]["ci95"][0] for t, r in zip(tasks, rates)]
        hi = [report["tasks"][t]["policies"][p]["ci95"][1] - r for t, r in zip(tasks, rates)]
        ax.bar(x + (i - (len(POLICIES) - 1) / 2) * width, rates, width, yerr=[lo, hi], capsize=3, label=p)
    ax.set_xticks(x, [t.removesuffix("-v1") for t in tasks], rotation=15)
    ax.set_ylim(0, 1)
    ax.set_ylabel("success rate (95% CI)")
    ax.set_title(f"closed-loop success, {report['eval_episodes']} episodes per task\n"
                 f"({report['episodes']} demonstrations per task, preset {report['preset']})", fontsize=10)
    ax.legend()
    return save_figure(fig, path, dpi=120)
