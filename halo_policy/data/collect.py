"""Collect expert demonstrations into a dataset directory, resumably and in parallel.

Episode i of a collection uses seed `seed + i`, so a killed run resumes by collecting exactly the
indices that are missing, and the same command always gives the same dataset. Alongside the stored
demonstrations, the guessing variant of the expert (`reactive=True`) is run on the same seeds
without rendering, to measure what a policy without memory reaches.
"""

from __future__ import annotations

import concurrent.futures as cf
import contextlib
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from tqdm import tqdm

from halo_policy import recipe
from halo_policy.data.store import DatasetError, DatasetStore, episode_filename
from halo_policy.data.lock import holds
from halo_policy.data.video import write_episode_video
from halo_policy.workers import process_pool



@dataclass(frozen=True)
class CollectionSpec:
    task: str
    preset: str
    episodes: int
    out: Path
    seed: int = 0
    workers: int = 1
    video: bool = False
    image_size: int = 64
    frame_every: int = recipe.FRAME_EVERY
    spurious: float = 0.0  # > 0: the training split with a spurious cue (docs/conditions.md)
    # > 0: every grasp and release first heads up to this many metres off, then corrects (experts.py)
    corrections: float = recipe.CORRECTIONS

    def __post_init__(self):
        from halo_policy.envs.registry import get_spec, resolve_config
        from halo_policy.data.rollout import MEMORY_STRIDE

        get_spec(self.task)  # unknown task ids raise with the list of known ones
        resolve_config(self.task, self.preset, **self.env_options())  # unknown presets, bad values raise
        for name in ("episodes", "workers", "frame_every"):
            if getattr(self, name) < 1:
                raise ValueError(f"--{name.replace('_', '-')} must be >= 1, got {getattr(self, name)}")
        if MEMORY_STRIDE % self.frame_every and self.frame_every % MEMORY_STRIDE:
            raise ValueError(f"--frame-every must divide the memory stride ({MEMORY_STRIDE}): 1, 2, 4 or 8 (or be a "
                             f"multiple of it, frames for VQA only, which training refuses); got {self.frame_every}")
        if self.image_size not in (64, 96):
            raise ValueError(f"--image-size must be 64 or 96, got {self.image_size}")
        if self.seed < 0:
            raise ValueError(f"--seed must be >= 0, got {self.seed}")
        if not 0 <= self.corrections <= 0.1:
            raise ValueError(f"--corrections must be in [0, 0.1] metres, got {self.corrections}")

    def identity(self) -> dict[str, Any]:
        """What a directory must agree on to be resumed or extended."""
        return {"task": self.task, "preset": self.preset, "seed": self.seed, "image_size": self.image_size,
                "frame_every": self.frame_every, "spurious": self.spurious, "corrections": self.corrections}

    def env_options(self) -> dict[str, Any]:
        return {"spurious": self.spurious} if self.spurious else {}


# --- worker side (one env per process, reused across episodes) --------------------------------
_ENVS: dict[tuple, Any] = {}


def _env(task: str, preset: str, image_size: int, render_every: int, options: dict | None = None):
    from halo_policy.envs.registry import make_env

    key = (task, preset, image_size, render_every, tuple(sorted((options or {}).items())))
    if key not in _ENVS:
        _ENVS[key] = make_env(task, preset, image_size=image_size, render_every=render_every, **(options or {}))
    return _ENVS[key]


def _record_one(spec: CollectionSpec, index: int) -> dict[str, Any]:
    from halo_policy.data.rollout import record_expert_episode

    env = _env(spec.task, spec.preset, spec.image_size, spec.frame_every, spec.env_options())
    ep = record_expert_episode(spec.task, spec.seed + index, spec.preset, frame_every=spec.frame_every, env=env,
                               corrections=spec.corrections)
    store = DatasetStore(spec.out)
    path = store.write_episode(index, ep)
    if spec.video:
        # frames are every `frame_every` control steps: this fps plays the episode in real time
        write_episode_video(ep, spec.out / "videos" / episode_filename(index).replace(".h5", ".mp4"),
                            fps=10 / spec.frame_every)
    return {"index": index, "success": ep.success, "steps": ep.num_steps, "path": str(path),
            "decision_correct": ep.meta.get("decision_correct")}


def _guess_one(spec: CollectionSpec, index: int) -> dict[str, Any]:
    """The guessing expert on seed `seed + index`, no frames kept (rendering only at reset)."""
    from halo_policy.data.rollout import run_expert

    env = _env(spec.task, spec.preset, spec.image_size, 10**9, spec.env_options())
    return run_expert(env, spec.seed + index, reactive=True)


# --- driver -----------------------------------------------------------------------------------
@holds(lambda spec, *a, **k: spec.out, "halo collect")
def collect(spec: CollectionSpec, progress: bool = True) -> dict[str, Any]:
    store = DatasetStore(spec.out)
    store.check_compatible(**spec.identity())
    store.clean_partial()  # a killed run's half-written episode
    manifest = store.read_manifest() | spec.identity() | {
        "cameras": ["agentview", "wrist"], "memory_stride": 8,
    }
    store.write_manifest(manifest)

    done = set(store.existing_indices())
    todo = [i for i in range(spec.episodes) if i not in done]
    guesses_done = {int(k): v for k, v in manifest.get("reactive_results", {}).items()}
    guess_todo = [i for i in range(spec.episodes) if i not in guesses_done]

    results: dict[int, dict] = {}
    with _pool(spec.workers) as pool:
        results.update(_run(pool, _record_one, spec, todo, f"{spec.task} demos", progress))
        guesses_done.update(_run(pool, _guess_one, spec, guess_todo, f"{spec.task} guessing", progress))

    successes = []
    for i in range(spec.episodes):
        if i in results:
            successes.append(results[i]["success"])
        else:
            try:
                with store.open_episode(i) as reader:
                    successes.append(reader.success)
            except DatasetError as e:
                raise DatasetError(f"{e}; delete that file and rerun to collect it again") from None
    guesses = [guesses_done[i] for i in range(spec.episodes)]
    summary = {
        "episodes": spec.episodes,
        "expert_success_rate": float(np.mean(successes)),
        "reactive_success_rate": float(np.mean([g["success"] for g in guesses])),
        "reactive_decision_accuracy": _mean_known([g["decision_correct"] for g in guesses]),
    }
    if spec.spurious:
        summary["spurious_agreement"] = spurious_agreement_rate(spec.out)
    store.write_manifest(store.read_manifest() | summary |
                         {"reactive_results": {str(i): g for i, g in guesses_done.items()}})
    return summary | {"collected_now": len(todo), "resumed_from": len(done)}


def spurious_agreement_rate(data_dir) -> float | None:
    """Share of a dataset's episodes whose spurious cue agrees with the hidden variable, measured
    from what each episode stored (`Task.spurious_agreement`); None if no episode has the cue."""
    from halo_policy.envs.registry import replay_task

    store = DatasetStore(data_dir)
    agree = []
    for i in store.existing_indices():
        with store.open_episode(i) as ep:
            task = replay_task(ep.task, ep.preset, ep.hidden, ep.events)
            first = ep.read("object_positions")[0]
            agree.append(task.spurious_agreement(dict(zip(ep.object_names, first))))
    return _mean_known(agree)


def _mean_known(values) -> float | None:
    known = [float(v) for v in values if v is not None]
    return float(np.mean(known)) if known else None


def _pool(workers: int):
    if workers == 1:
        return contextlib.nullcontext(None)  # in this process: no spawn cost for one worker
    # spawn: each worker makes its own EGL context; forking one is not safe
    return process_pool(workers)


def _run(pool, fn, spec, indices, desc, progress) -> dict[int, dict]:
    out: dict[int, dict] = {}
    if not indices:
        return out
    with tqdm(total=len(indices), desc=desc, unit="ep", disable=not progress, leave=False) as bar:
        if pool is None:
            for i in indices:
                out[i] = fn(spec, i)
                bar.update()
            return out
        futures = {pool.submit(fn, spec, i): i for i in indices}
        for fut in cf.as_completed(futures):
            out[futures[fut]] = fut.result()
            bar.update()
    return out
