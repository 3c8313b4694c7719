"""`halo bench`: the paper's tables on our tasks, every cell (task x policy x seed) trained and
evaluated in the shared harness (`halo_policy.stages`).

Resumable: a cell whose evaluation exists is read back, an interrupted training resumes. One cell's
failure is recorded with its error and the rest go on. Cells run `jobs` at a time, each in its own
process with one torch thread (on 2 cores, two 1-thread trainings side by side ran as fast each as
one 2-thread training alone).

Conditions (docs/conditions.md): `clean` trains on the usual demonstrations and evaluates as usual;
`stressed` evaluates the same runs under the drift stressors `DEFAULT_STRESS`; `spurious` trains
on a split whose spurious cue agrees with the hidden variable in 90% of the demonstrations and
evaluates on the usual seeds, where the cue is independent of it.

Writes OUT/results.json (one record per cell and condition), OUT/results.md (per condition, Table
I: methods x tasks with their memory type, the average and the failure shares; Table III: the
retrieval ablations) and OUT/results.png (success per task and policy with 95% intervals).
"""

from __future__ import annotations

import concurrent.futures as cf
import contextlib
import time
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

from halo_policy import presets
from halo_policy.workers import process_pool
from halo_policy.data.lock import holds, waiting

DEFAULT_POLICIES = ("halo", "halo_no_vqa", "standard_transformer", "no_memory", "oracle")
# Table III: retrieval in place of top-k, and HALO with other options (NAME:key=value)
ABLATION_POLICIES = ("window", "strided", "hierarchical", "gated")
CONDITIONS = ("clean", "spurious", "stressed")
SPURIOUS_P = 0.9
EVAL_SECONDS_PER_EPISODE = 2.0  # for the estimate of the remaining time (measured: 1-2 s on quick tasks)


@dataclass
class BenchSpec:
    out: Path
    preset: str = "quick"
    tasks: list[str] = field(default_factory=list)  # empty: every registered task
    policies: list[str] = field(default_factory=lambda: list(DEFAULT_POLICIES))
    seeds: list[int] = field(default_factory=lambda: [1])
    conditions: list[str] = field(default_factory=lambda: ["clean"])
    episodes: int | None = None
    train_minutes: float | None = None
    eval_episodes: int | None = None
    jobs: int | None = None
    workers: int = 2  # collection workers
    progress: bool = True
    tables_only: bool = False  # write the tables of the cells done so far; collect, train and evaluate nothing
    shard: str | None = None  # "I/N": run only the I-th of N disjoint shares of the cells (1-based)
    train_overrides: dict = field(default_factory=dict)  # TrainConfig fields (tests: tiny runs)
    policy_overrides: dict = field(default_factory=dict)  # PolicyConfig fields
    device: str = "auto"  # every cell's training and evaluation: auto (a CUDA GPU when present), cpu, cuda, cuda:N

    def __post_init__(self):
        from halo_policy.envs import get_spec, task_ids
        from halo_policy.suite import REMOVED_TASKS
        from halo_policy.models.registry import policy_names
        from halo_policy.stages import fill_from_preset, parse_policy

        fill_from_preset(self, presets.BENCH)
        self.out = Path(self.out)
        self.tasks = list(self.tasks) or task_ids()
        for t in self.tasks:
            if t in REMOVED_TASKS:
                get_spec(t)  # raises, naming the v1 successor
        unknown = sorted(set(self.tasks) - set(task_ids()))
        if unknown:
            raise ValueError(f"unknown task(s) {unknown}; known: {', '.join(task_ids())}")
        bad = [s for s in self.policies if parse_policy(s)[0] not in policy_names()]
        if bad:
            raise ValueError(f"unknown policy(s) {bad}; known: {', '.join(policy_names())}")
        if not self.seeds or not self.policies or not self.conditions:
            raise ValueError("need at least one policy, one seed and one condition")
        self.check_options()
        if self.shard is not None:
            i, _, n = str(self.shard).partition("/")
            if not (i.isdigit() and n.isdigit() and 1 <= int(i) <= int(n)):
                raise ValueError(f"shard must be I/N with 1 <= I <= N, e.g. 2/4; got {self.shard!r}")
            self.shard = f"{int(i)}/{int(n)}"
        bad = sorted(set(self.conditions) - set(CONDITIONS))
        if bad:
            raise ValueError(f"unknown condition(s) {bad}; choose from {', '.join(CONDITIONS)}")
        if self.jobs < 1 or self.eval_episodes < 1 or self.episodes < 2:
            raise ValueError(f"jobs >= 1, eval_episodes >= 1 and episodes >= 2 needed; got {self.jobs}, "
                             f"{self.eval_episodes}, {self.episodes}")

    @property
    def shard_of(self) -> tuple[int, int] | None:
        """(I, N) of `--shard I/N`, or None."""
        return None if self.shard is None else tuple(int(x) for x in self.shard.split("/"))

    @property
    def results_stem(self) -> str:
        """The tables' file stem: a shard's hold its own cells, beside the others'."""
        return "results" if self.shard is None else "results.shard-{}-of-{}".format(*self.shard_of)

    def check_options(self) -> None:
        """Every cell's policy and training options, and the seeds, checked before any demonstration is
        collected (else a typo in `halo:k=abc` surfaces after an hour of collecting and training)."""
        from halo_policy.models.registry import policy_config
        from halo_policy.stages import parse_policy
        from halo_policy.train.loop import TRAIN_PRESETS

        bad = [s for s in self.seeds if isinstance(s, bool) or not isinstance(s, int) or s < 0]
        if bad:
            raise ValueError(f"seeds must be whole numbers >= 0, got {bad}")
        for spec in self.policies:
            name, options = parse_policy(spec)
            try:  # sizes that training reads from the data stand in as 1 and a 4x4 token grid
                policy_config(name, self.preset, **({"feature_dim": 1, "n_tokens": 16} | self.policy_overrides | options))
            except (TypeError, ValueError) as e:
                raise ValueError(f"policy {spec!r}: {e}") from None
        try:
            replace(TRAIN_PRESETS[self.preset], **self.train_overrides)
        except (TypeError, ValueError) as e:
            raise ValueError(f"training option: {e}") from None


def run_label(policy: str) -> str:
    """A directory name for a policy spec: 'halo:k=4' -> 'halo__k4'."""
    name, _, options = policy.partition(":")
    return name + ("__" + options.replace("=", "").replace(",", "_") if options else "")


def _splits(spec: BenchSpec) -> dict[str, dict[str, str]]:
    """Training split -> the evaluations of its runs (condition -> stressors)."""
    from halo_policy.envs.stressors import DEFAULT_STRESS

    stress = ",".join(f"{k}={v}" for k, v in DEFAULT_STRESS.to_dict().items())
    splits: dict[str, dict[str, str]] = {}
    for c in spec.conditions:
        split = "spurious" if c == "spurious" else "clean"
        splits.setdefault(split, {})[c] = stress if c == "stressed" else ""
    return splits


def _cell_keys(spec: BenchSpec) -> list[tuple]:
    """(split, evaluations, task, policy, seed) of every cell, in table order; with `shard` I/N, the
    I-th of N contiguous shares (contiguous: neighbouring cells share a task's data)."""
    keys = [(split, evaluations, t, p, s) for split, evaluations in _splits(spec).items() for t in spec.tasks
            for p in spec.policies for s in spec.seeds]
    if spec.shard is None or spec.tables_only:
        return keys
    i, n = spec.shard_of
    return keys[(i - 1) * len(keys) // n: i * len(keys) // n]


def _cells(spec: BenchSpec, keys: list[tuple], prepared: dict) -> list:
    from halo_policy.stages import Cell

    return [Cell(task=t, policy=p, seed=s, data=prepared[(t, split)].data,
                 run_dir=spec.out / "runs" / t / run_label(p) / (f"seed{s}" + ("-spurious" if split == "spurious" else "")),
                 preset=spec.preset, train_minutes=spec.train_minutes, eval_episodes=spec.eval_episodes,
                 questions=prepared[(t, split)].questions, workers=1, progress=False,
                 train_overrides=spec.train_overrides, policy_overrides=spec.policy_overrides, evaluations=evaluations, device=spec.device)
            for split, evaluations, t, p, s in keys]


def _lock_dir(spec: BenchSpec) -> Path | None:
    """What a bench holds: its output directory, or with a shard only that shard's share of it (shards
    run side by side on one directory); nothing for --tables-only, which writes only the tables."""
    if spec.tables_only:
        return None
    if spec.shard is None:
        return spec.out
    return spec.out / f".{spec.results_stem.removeprefix('results.')}"


def _done(cell) -> bool:
    from halo_policy.stages import eval_file, read_json

    for condition in cell.evaluations:
        ev = read_json(cell.run_dir / eval_file(condition))
        if ev is None or ev.get("num_episodes") != cell.eval_episodes:
            return False
    return True


# a cell's training minutes at its preset's epochs, where no time budget caps them (measured on 2 cores,
# two cells at a time, 300 epochs: 7-15 minutes, mean 10; presets.py BENCH)
TRAIN_MINUTES_AT_THE_EPOCHS = {"quick": 10.0}


def estimate_minutes(spec: BenchSpec, todo: int) -> float:
    """Minutes the cells still to run should take: training (the budget, or the measured time of the
    preset's epochs) plus evaluation, `jobs` at a time."""
    train = spec.train_minutes or TRAIN_MINUTES_AT_THE_EPOCHS.get(spec.preset, 20.0)
    per_cell = train + spec.eval_episodes * EVAL_SECONDS_PER_EPISODE / 60
    return per_cell * -(-todo // spec.jobs)


def _init_worker() -> None:
    import torch

    torch.set_num_threads(1)


def _run_cell(cell) -> list[dict[str, Any]]:
    from halo_policy.stages import train_and_evaluate

    try:
        return train_and_evaluate(cell, say=lambda *_: None)
    except Exception as e:  # noqa: BLE001 - one cell's failure is recorded, the bench goes on
        return [{"task": cell.task, "policy": cell.policy, "seed": cell.seed, "condition": c,
                 "error": f"{type(e).__name__}: {e}"} for c in cell.evaluations]


@holds(lambda spec, *a, **k: _lock_dir(spec), "halo bench")
def run_bench(spec: BenchSpec, say=print) -> dict[str, Any]:
    """Run (or resume) every cell; writes results.json, results.md and results.png in spec.out."""
    from tqdm import tqdm

    from halo_policy.data.store import write_json
    from halo_policy.stages import VQA_POLICIES, parse_policy, prepare_task

    started = time.perf_counter()
    with_vqa = any(parse_policy(p)[0] in VQA_POLICIES for p in spec.policies)
    keys = _cell_keys(spec)
    needed = list(dict.fromkeys((t, split) for split, _, t, _, _ in keys))  # the tasks these cells train on
    if spec.tables_only:  # a done cell reads its saved results back and needs no data
        from types import SimpleNamespace

        prepared = {k: SimpleNamespace(data=None, questions=None) for k in needed}
    else:
        # shards that share a task wait for each other's collection instead of refusing it
        with waiting() if spec.shard else contextlib.nullcontext():
            prepared = {(t, split): prepare_task(spec.out, t, spec.preset, spec.episodes, workers=spec.workers,
                                                 vqa=with_vqa, progress=spec.progress, say=say,
                                                 augment_copies=spec.train_overrides.get("augment_copies", 2),
                                                 spurious=SPURIOUS_P if split == "spurious" else 0.0)
                        for t, split in needed}
    cells = _cells(spec, keys, prepared)
    done = [c for c in cells if _done(c)]
    todo = [] if spec.tables_only else [c for c in cells if c not in done]
    if spec.tables_only:
        say(f"{len(cells)} cells, {len(done)} done; tables of those, nothing run")
    else:
        say(f"{len(cells)} cells, {len(done)} already done; {len(todo)} to run, {spec.jobs} at a time: "
            f"about {estimate_minutes(spec, len(todo)):.0f} min")
    records: dict[tuple, list] = {}
    bar = tqdm(total=len(cells), desc="bench", unit="cell", disable=not spec.progress)
    for c in done:
        records[c.run_dir] = _run_cell(c)  # reads the saved results back
        bar.update()
    pool_started = time.perf_counter()
    cell_minutes: list[float] = []

    def finish(c, recs: list[dict], finished: int) -> None:
        records[c.run_dir] = recs
        bar.update()
        outcome = ", ".join(f"{r['condition']} {r['success_rate']:.2f}" if "error" not in r else "error" for r in recs)
        bar.set_postfix_str(f"{c.task} {c.policy} s{c.seed}: {outcome}")
        # a line per cell, for logs (where the bar is off); the time left from the cells' own measured
        # minutes, `jobs` at a time, which beats the first estimate when cells stop early at their
        # epoch cap (the pool's wall time per finished cell counts the cells still running as nothing)
        elapsed = (time.perf_counter() - pool_started) / 60
        cell_minutes.append(sum(r.get("train_minutes", 0) + r.get("eval_seconds", 0) / 60
                                for r in recs if "error" not in r))
        left = sum(cell_minutes) / len(cell_minutes) * (len(todo) - finished) / spec.jobs
        (bar.write if spec.progress else say)(
            f"[{finished}/{len(todo)}] {c.task} {c.policy} seed {c.seed}: {outcome}; "
            f"{elapsed:.0f} min so far, about {left:.0f} min left")

    if spec.jobs == 1 or not todo:
        for finished, c in enumerate(todo, 1):
            finish(c, _run_cell(replace(c, progress=spec.progress)), finished)
    else:
        with process_pool(spec.jobs, initializer=_init_worker) as pool:
            futures = {pool.submit(_run_cell, c): c for c in todo}
            for finished, fut in enumerate(cf.as_completed(futures), 1):
                finish(futures[fut], fut.result(), finished)
    bar.close()
    ordered = [r for c in cells if c.run_dir in records for r in records[c.run_dir]]
    for r in ordered:
        if "error" in r:
            say(f"cell failed: {r['task']} {r['policy']} seed {r['seed']} ({r['condition']}): {r['error']}")
    results = {"preset": spec.preset, "tasks": spec.tasks, "policies": spec.policies, "seeds": spec.seeds,
               "conditions": spec.conditions,
               "episodes": spec.episodes, "eval_episodes": spec.eval_episodes, "train_minutes": spec.train_minutes,
               "wall_minutes": None if spec.tables_only else (time.perf_counter() - started) / 60,
               "cells": len(cells), "cells_done": len(records), "shard": spec.shard, "records": ordered}
    stem = spec.results_stem  # `--tables-only` writes the whole table
    write_json(spec.out / f"{stem}.json", results)
    (spec.out / f"{stem}.md").write_text(format_tables(results))
    plot_results(results, spec.out / f"{stem}.png")
    return results


# --- tables ---------------------------------------------------------------------------------------
def aggregate(records: list[dict], task: str, policy: str, condition: str = "clean") -> dict[str, Any] | None:
    """Mean success over seeds, its spread, and the Wilson interval of all episodes pooled."""
    from halo_policy.eval.metrics import wilson_interval

    rs = [r for r in records if r["task"] == task and r["policy"] == policy and "error" not in r
          and r.get("condition", "clean") == condition]
    if not rs:
        return None
    rates = [r["success_rate"] for r in rs]
    succ, n = sum(r["successes"] for r in rs), sum(r["episodes"] for r in rs)

    def mean_of(key):
        vals = [r[key] for r in rs if r.get(key) is not None]
        return float(np.mean(vals)) if vals else None

    # decision accuracy pooled over the seeds' decided episodes: where success sits at the floor because
    # manipulation fails, this is what still shows the memory
    decided = [r for r in rs if r.get("decision_accuracy") is not None and r.get("decisions")]
    n_decided = sum(r["decisions"] for r in decided)
    accuracy = (sum(r["decision_accuracy"] * r["decisions"] for r in decided) / n_decided if n_decided
                else mean_of("decision_accuracy"))
    return {"success": float(np.mean(rates)), "std": float(np.std(rates)), "seeds": len(rs),
            "ci95": list(wilson_interval(succ, n)), "decision_accuracy": accuracy, "decisions": n_decided,
            "memory_failure_rate": mean_of("memory_failure_rate"),
            "manipulation_failure_rate": mean_of("manipulation_failure_rate")}


def _cell_text(a: dict | None, ran: bool) -> str:
    if a is None:
        return "failed" if ran else "not run"
    if a["seeds"] > 1:
        return f"{a['success']:.2f} ± {a['std']:.2f}"
    return f"{a['success']:.2f} [{a['ci95'][0]:.2f}, {a['ci95'][1]:.2f}]"


def _table(results: dict, policies: list[str], condition: str) -> list[str]:
    from halo_policy.envs import get_spec

    tasks = results["tasks"]
    head = ["method", *(f"{t.removesuffix('-v1')} ({get_spec(t).memory_type})" for t in tasks), "average",
            "decision acc.", "memory fail", "manip. fail"]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for p in policies:
        aggs = [aggregate(results["records"], t, p, condition) for t in tasks]
        ok = [a for a in aggs if a is not None]
        ran = [any(r["task"] == t and r["policy"] == p and r.get("condition", "clean") == condition
                   for r in results["records"]) for t in tasks]
        partial = "*" if not all(ran) else ""  # averaged over the tasks run so far
        avg = lambda key: (f"{np.mean([a[key] for a in ok if a[key] is not None]):.2f}{partial}"  # noqa: E731
                           if ok and any(a[key] is not None for a in ok) else "n/a")
        lines.append("| " + " | ".join([p, *(_cell_text(a, r) for a, r in zip(aggs, ran)), avg("success"),
                                        avg("decision_accuracy"),
                                        avg("memory_failure_rate"), avg("manipulation_failure_rate")]) + " |")
    return lines


def _epochs_table(results: dict, policies: list[str], condition: str) -> list[str]:
    """Epochs each cell trained (mean over seeds): under a time cap a slower machine or a heavier
    policy trains fewer, which the success columns alone do not show."""
    tasks = results["tasks"]
    lines = ["| method | " + " | ".join(t.removesuffix("-v1") for t in tasks) + " |", "|" + "---|" * (len(tasks) + 1)]
    for p in policies:
        row = []
        for t in tasks:
            eps = [r["epochs"] for r in results["records"] if r["task"] == t and r["policy"] == p
                   and r.get("condition", "clean") == condition and r.get("epochs") is not None]
            row.append(f"{np.mean(eps):.0f}" if eps else "n/a")
        lines.append(f"| {p} | " + " | ".join(row) + " |")
    return lines


def format_tables(results: dict) -> str:
    """results.md: Table I (methods) and Table III (retrieval ablations, with halo for reference)."""
    ablations = [p for p in results["policies"] if p.partition(":")[0] in ABLATION_POLICIES or ":" in p]
    methods = [p for p in results["policies"] if p not in ablations]
    seeds = ", ".join(map(str, results["seeds"]))
    cell = "mean ± std over seeds" if len(results["seeds"]) > 1 else "success rate [95% Wilson interval]"
    out = [f"# halo bench, preset {results['preset']}", "",
           f"{results['episodes']} demonstrations per task, {results['eval_episodes']} evaluation episodes per cell, "
           f"seeds {seeds}, {results['train_minutes'] or 'the preset'} training minutes per cell; cells: {cell}. "
           "Decision accuracy: the share of decided episodes whose memory decision was right, pooled over seeds; "
           "it and the failure columns (shares of all episodes, docs/failures.md) are averaged over tasks.", ""]
    if results.get("cells_done", results.get("cells")) != results.get("cells"):
        out += [f"**{results['cells_done']} of {results['cells']} cells done**; averages marked * are over the "
                "tasks run so far.", ""]
    conditions = results.get("conditions", ["clean"])
    for condition in conditions:
        tag = f" ({condition})" if len(conditions) > 1 else ""
        out += [f"## Table I{tag}: success rate per task", "", *_table(results, methods, condition), ""]
        if ablations:
            ref = [p for p in ("halo",) if p in results["policies"]]
            out += [f"## Table III{tag}: retrieval ablations", "", *_table(results, ref + ablations, condition), ""]
        out += [f"## Epochs trained per cell{tag}", "", *_epochs_table(results, methods + ablations, condition), ""]
    failed = [r for r in results["records"] if "error" in r]
    if failed:
        out += ["## Failed cells", ""] + [f"- {r['task']} {r['policy']} seed {r['seed']} ({r.get('condition')}): "
                                          f"{r['error']}" for r in failed]
    return "\n".join(out) + "\n"


def plot_results(results: dict, path: Path) -> Path:
    """Success per task (groups) and policy (bars), with the pooled 95% Wilson interval."""
    from halo_policy.plotting import pyplot, save_figure

    plt = pyplot()

    tasks, conditions = results["tasks"], results.get("conditions", ["clean"])
    policies = [(p, c) for c in conditions for p in results["policies"]]
    x = np.arange(len(tasks))
    width = 0.8 / len(policies)
    fig, ax = plt.subplots(figsize=(max(6.0, 0.35 * len(tasks) * len(policies) + 3), 4.0))
    for i, (p, c) in enumerate(policies):
        aggs = [aggregate(results["records"], t, p, c) for t in tasks]
        rates = np.array([a["success"] if a else np.nan for a in aggs])
        lo = [a["success"] - a["ci95"][0] if a else 0 for a in aggs]
        hi = [a["ci95"][1] - a["success"] if a else 0 for a in aggs]
        ax.bar(x + (i - (len(policies) - 1) / 2) * width, rates, width, yerr=[np.maximum(lo, 0), np.maximum(hi, 0)],
               capsize=2, label=p if len(conditions) == 1 else f"{p} ({c})")
    ax.set_xticks(x, [t.removesuffix("-v1") for t in tasks], rotation=15)
    ax.set_ylim(0, 1)
    ax.set_ylabel("success rate (95% CI)")
    ax.set_title(f"halo bench ({results['preset']}): {results['eval_episodes']} episodes per cell, "
                 f"seeds {', '.join(map(str, results['seeds']))}", fontsize=10)
    ax.legend(fontsize=8, ncol=min(len(policies), 4))
    return save_figure(fig, path, dpi=120)
