"""Drift stressors for evaluation: perturbations that make errors build up in a long closed loop.

`StressedEnv(env, Stressors(...))` wraps a HaloEnv. Each stressor's strength is one number (0: off):

- `action_noise`: std of Gaussian noise added to every executed action (action units; an action
  of 1 moves the setpoint 2 cm), clipped to [-1, 1].
- `push_prob`, `push_speed`: at each control step, with probability `push_prob`, the hand or one of
  the task's free objects (drawn uniformly) gets a horizontal velocity kick of `push_speed` m/s.
- `obs_noise`: std of Gaussian noise on the observation: on pixels (in units of the 0-255 range, so
  0.05 is about 13 levels) and on the proprioception (metres).
- `lighting`: every `CHANGE_EVERY` steps the headlight's brightness is redrawn in [1 - s, 1 + s]
  times its build value, and the table's colour is tinted by up to s (a texture change).

The perturbations are drawn from their own generator, seeded by the episode's seed, so a stressed
episode is as reproducible as a clean one. The privileged scripted expert reads the true state, so
only the physical stressors (`action_noise`, pushes) can make it fail. `benchmarks/bench_stressors.py`
measures its success under each.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, fields

import numpy as np

CHANGE_EVERY = 40  # control steps between lighting and texture changes


@dataclass(frozen=True)
class Stressors:
    action_noise: float = 0.0
    push_prob: float = 0.0
    push_speed: float = 0.3
    obs_noise: float = 0.0
    lighting: float = 0.0

    def __post_init__(self):
        for f in fields(self):
            if getattr(self, f.name) < 0:
                raise ValueError(f"stressor {f.name} must be >= 0, got {getattr(self, f.name)}")
        if self.push_prob > 1:
            raise ValueError(f"stressor push_prob is a probability, got {self.push_prob}")
        if self.lighting >= 1:
            raise ValueError(f"stressor lighting must be < 1 (a brightness factor 1 +- s), got {self.lighting}")

    @classmethod
    def parse(cls, text: str | None) -> "Stressors":
        """'action_noise=0.1,push_prob=0.02' -> Stressors; '' or None -> no stressor."""
        known = {f.name for f in fields(cls)}
        values = {}
        for item in filter(None, (text or "").split(",")):
            key, eq, value = item.partition("=")
            if not eq or key not in known:
                raise ValueError(f"stressor {item!r}: expected NAME=NUMBER with NAME one of {sorted(known)}")
            try:
                values[key] = float(value)
            except ValueError:
                raise ValueError(f"stressor {key}: {value!r} is not a number") from None
        return cls(**values)

    @property
    def active(self) -> bool:
        return bool(self.action_noise or (self.push_prob and self.push_speed) or self.obs_noise or self.lighting)

    def to_dict(self) -> dict[str, float]:
        return asdict(self)


# the `stressed` condition of `halo bench`: every stressor at a strength the expert mostly survives
DEFAULT_STRESS = Stressors(action_noise=0.1, push_prob=0.01, push_speed=0.3, obs_noise=0.02, lighting=0.3)


class StressedEnv:
    """A HaloEnv with stressors; every other attribute is the wrapped env's."""

    def __init__(self, env, stressors: Stressors):
        self.env, self.stressors = env, stressors
        self.rng = np.random.default_rng(0)
        m = env.model
        self._light = (m.vis.headlight.diffuse.copy(), m.vis.headlight.ambient.copy())
        # every scene has a table top, in pieces around a chute's hole (envs/scene.py)
        self._table = [g for g in range(m.ngeom) if m.geom(g).name.rstrip("0123456789") == "table"]
        self._table_rgba = m.geom_rgba[self._table].copy()
        self._free = [m.body(n).jntadr[0] for n in env.task.annotated_objects()
                      if m.body(n).jntnum and m.jnt_type[m.body(n).jntadr[0]] == 0]  # free joints

    def __getattr__(self, name):
        return getattr(self.env, name)

    def reset(self, seed: int | None = None, options=None):
        self.rng = np.random.default_rng([0 if seed is None else int(seed), 7919])
        self._restore()
        obs, info = self.env.reset(seed=seed, options=options)
        return self._noisy(obs), info

    def step(self, action):
        s, env = self.stressors, self.env
        if env.step_count % CHANGE_EVERY == 0 and s.lighting:
            self._relight()
        action = np.asarray(action, dtype=np.float64)
        if s.action_noise:
            action = np.clip(action + self.rng.normal(0.0, s.action_noise, action.shape), -1.0, 1.0)
        if s.push_prob and self.rng.random() < s.push_prob:
            self._push()
        obs, reward, terminated, truncated, info = env.step(action)
        return self._noisy(obs), reward, terminated, truncated, info

    def close(self):
        self._restore()
        self.env.close()

    # --- the perturbations -----------------------------------------------------------------------
    def _push(self) -> None:
        env, speed = self.env, self.stressors.push_speed
        angle = self.rng.uniform(0, 2 * np.pi)
        kick = speed * np.array([np.cos(angle), np.sin(angle)])
        target = int(self.rng.integers(len(self._free) + 1))
        if target == len(self._free):  # the hand: its x and y slide joints
            env.data.qvel[env.hand_dadr[0]] += kick[0]
            env.data.qvel[env.hand_dadr[1]] += kick[1]
        else:
            dof = env.model.jnt_dofadr[self._free[target]]
            env.data.qvel[dof:dof + 2] += kick

    def _relight(self) -> None:
        s, m = self.stressors.lighting, self.env.model
        factor = self.rng.uniform(1 - s, 1 + s)
        m.vis.headlight.diffuse[:] = np.clip(self._light[0] * factor, 0, 1)
        m.vis.headlight.ambient[:] = np.clip(self._light[1] * factor, 0, 1)
        tint = self.rng.uniform(-s, s, 3)
        m.geom_rgba[self._table, :3] = np.clip(self._table_rgba[:, :3] + tint, 0, 1)

    def _restore(self) -> None:
        m = self.env.model
        m.vis.headlight.diffuse[:], m.vis.headlight.ambient[:] = self._light
        m.geom_rgba[self._table] = self._table_rgba

    def _noisy(self, obs: dict) -> dict:
        sd = self.stressors.obs_noise
        if not sd:
            return obs
        out = {}
        for key, value in obs.items():
            if value.dtype == np.uint8:
                noise = self.rng.normal(0.0, 255.0 * sd, value.shape)
                out[key] = np.clip(value.astype(np.float64) + noise, 0, 255).astype(np.uint8)
            else:
                out[key] = (value + self.rng.normal(0.0, sd, value.shape)).astype(value.dtype)
        return out
