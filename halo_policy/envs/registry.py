"""Task registry: `@register_task` records a Task class with its presets; `make_env` builds the env.

Every task is also registered with Gymnasium as `<Name>-v1`, e.g. `gym.make("RetrieveObject-v1",
preset="paper")`.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any

import gymnasium as gym

from halo_policy.presets import NAMES as PRESETS
from halo_policy.suite import removed_task_error
@dataclass(frozen=True)
class TaskSpec:
    env_id: str
    task_cls: type
    config_cls: type
    presets: dict[str, Any]  # preset name -> config instance

    @property
    def memory_type(self) -> str:
        return self.task_cls.memory_type

    @property
    def description(self) -> str:
        return (self.task_cls.__doc__ or "").strip().splitlines()[0]


_TASKS: dict[str, TaskSpec] = {}


def register_task(env_id: str, config_cls: type, presets: dict[str, Any]):
    """Class decorator: record a Task under `env_id` (refuses duplicates and missing presets)."""

    def wrap(task_cls):
        if env_id in _TASKS:
            raise ValueError(f"task id {env_id!r} is already registered")
        missing = set(PRESETS) - set(presets)
        if missing:
            raise ValueError(f"task {env_id!r} lacks presets {sorted(missing)}")
        _TASKS[env_id] = TaskSpec(env_id, task_cls, config_cls, dict(presets))
        return task_cls

    return wrap


def task_ids() -> list[str]:
    return list(_TASKS)


def get_spec(env_id: str) -> TaskSpec:
    removed = removed_task_error(env_id)
    if removed:
        raise ValueError(removed)
    if env_id not in _TASKS:
        raise ValueError(f"unknown task id {env_id!r}; known tasks: {', '.join(_TASKS)}")
    return _TASKS[env_id]


def resolve_config(env_id: str, preset: str = "quick", **overrides):
    """The preset's task config with `overrides` applied; unknown names or values raise ValueError."""
    spec = get_spec(env_id)
    if preset not in PRESETS:
        raise ValueError(f"unknown preset {preset!r}; choose one of {', '.join(PRESETS)}")
    config = spec.presets[preset]
    fields = {f.name for f in dataclasses.fields(config)}
    unknown = set(overrides) - fields
    if unknown:
        raise ValueError(f"unknown option(s) {sorted(unknown)} for {env_id}; options: {sorted(fields)}")
    return dataclasses.replace(config, **overrides)  # __post_init__ validates values


def replay_task(env_id: str, preset: str, hidden: dict, events: list[dict]):
    """A task object (no env) holding a stored episode's hidden variable and events: what the
    features computed from those alone need (`Task.oracle_features`)."""
    from halo_policy.envs.base import Event

    task = get_spec(env_id).task_cls(resolve_config(env_id, preset))
    task.hidden = dict(hidden)
    task.events = [Event(e["name"], int(e["step"])) for e in events]
    return task


def make_env(env_id: str, preset: str = "quick", image_size: int = 64, render_every: int = 1,
             render_mode: str | None = "rgb_array", **overrides):
    from halo_policy.envs.base import HaloEnv

    spec = get_spec(env_id)
    config = resolve_config(env_id, preset, **overrides)
    task = spec.task_cls(config)
    return HaloEnv(task, image_size=image_size, render_every=render_every, max_steps=config.max_steps,
                   render_mode=render_mode)


def register_with_gymnasium() -> None:
    for env_id in _TASKS:
        if env_id not in gym.registry:
            gym.register(id=env_id, entry_point="halo_policy.envs.registry:make_env",
                         kwargs={"env_id": env_id}, disable_env_checker=True)
