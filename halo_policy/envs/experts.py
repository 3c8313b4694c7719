"""Scripted experts: waypoint skills written as generators that yield one action per control step.

Diversity comes from a per-episode `Style` (speed, pauses, waypoint jitter, action noise) drawn
from the episode's generator, so the same seed gives the same demonstration. Experts read the
privileged state of the scene; the memory they stand for is the task's hidden variable, which the
reactive variant replaces by a guess drawn from its prior.
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass

import numpy as np

from halo_policy.envs import scene as sc
from halo_policy.envs.base import MAX_DELTA

OPEN, CLOSED = -1.0, 1.0
LIFT_Z = 0.20  # palm height for carrying over bin walls and covers
Skill = Iterator[np.ndarray]


@dataclass
class Style:
    speed: float  # fraction of the maximal step, per episode
    noise: float  # action noise std in action units
    jitter: float  # waypoint jitter in metres
    max_pause: int  # steps of pause between skills, drawn up to this

    @classmethod
    def sample(cls, rng: np.random.Generator) -> "Style":
        return cls(speed=float(rng.uniform(0.55, 1.0)), noise=float(rng.uniform(0.02, 0.08)),
                   jitter=float(rng.uniform(0.0, 0.006)), max_pause=int(rng.integers(0, 4)))


class ScriptedExpert:
    """Base expert. Subclasses implement `script()`, a generator of actions using the skills."""

    def __init__(self, env, rng: np.random.Generator, reactive: bool = False):
        self.env = env
        self.task = env.task
        self.rng = rng
        self.reactive = reactive
        self.style = Style.sample(rng)
        # the expert's belief about the hidden variable: the truth (perfect memory) or a guess
        self.belief = self.task.guess_hidden(rng) if reactive else dict(self.task.hidden)
        self.grip = OPEN
        self.miss, self._miss_rng = 0.0, None  # add_corrections
        self.aim = np.zeros(2)  # aim_off
        self.decision_step: int | None = None
        self._plan = self.script()
        self.done = False

    def script(self) -> Skill:
        raise NotImplementedError

    def act(self) -> np.ndarray:
        try:
            return next(self._plan).astype(np.float32)
        except StopIteration:
            self.done = True
            return np.array([0, 0, 0, self.grip], np.float32)

    def add_corrections(self, miss: float, rng: np.random.Generator) -> None:
        """Corrective demonstrations: every grasp and every release first descends towards a point
        up to `miss` metres off its target in x and y (drawn from `rng`), then moves over the target
        and goes on. Clean demonstrations always arrive centred, so a policy never sees how to
        recover from a hand that is off; these show it, with the action that corrects it. (A block
        dropped 2.5 cm off a bin's centre along the fingers' axis cannot be grasped again: an open
        finger meets the wall.)"""
        self.miss, self._miss_rng = float(miss), rng

    def aim_off(self, dx: float, dy: float) -> None:
        """Aim every grasp, release and press `(dx, dy)` metres off its target, without correcting:
        the error a policy learned from 64 px frames makes (1 cm is under a pixel in the agent view).
        The tasks' tolerance tests ask the expert to succeed like this 3 cm off in x, y and both."""
        self.aim = np.array([dx, dy], dtype=float)

    def aimed(self, x: float, y: float) -> tuple[float, float]:
        return float(x + self.aim[0]), float(y + self.aim[1])

    def mark_decision(self) -> None:
        """Called by scripts at the step where the remembered information decides the action."""
        if self.decision_step is None:
            self.decision_step = self.env.step_count

    # --- skills --------------------------------------------------------------------------------
    def _action(self, delta: np.ndarray, speed: float) -> np.ndarray:
        a = np.clip(delta / MAX_DELTA, -speed, speed)
        a = a + self.rng.normal(0.0, self.style.noise, 3)
        return np.concatenate([np.clip(a, -1, 1), [self.grip]])

    def move_to(self, target, tol: float = 0.004, max_steps: int = 120, speed: float | None = None,
                jitter: bool = True) -> Skill:
        target = np.asarray(target, dtype=float).copy()
        if jitter:
            target[:2] += self.rng.uniform(-1, 1, 2) * self.style.jitter
        speed = self.style.speed if speed is None else speed
        for _ in range(max_steps):
            delta = target - self.env.hand_pos()
            if np.linalg.norm(delta) < tol:
                return
            yield self._action(delta, speed)

    def hold(self, steps: int) -> Skill:
        for _ in range(int(steps)):
            yield self._action(np.zeros(3), 0.0)

    def pause(self) -> Skill:
        yield from self.hold(self.rng.integers(0, self.style.max_pause + 1))

    def set_grip(self, grip: float, steps: int = 6) -> Skill:
        self.grip = grip
        yield from self.hold(steps)

    def grasp(self, pos, lift_z: float = LIFT_Z) -> Skill:
        """Pick whatever is centred at `pos` (its centre between the fingertips) and lift it."""
        x, y, z = pos
        x, y = self.aimed(x, y)
        z = max(z + sc.GRASP_Z_ABOVE, sc.PALM_MIN_Z)  # the palm height to close at
        yield from self.set_grip(OPEN, 2)
        yield from self.move_to((x, y, lift_z), tol=0.01)
        if self.miss:  # high enough (fingertips ~3 cm over the object's top) to slide across it
            ex, ey = self._miss_rng.uniform(-1, 1, 2) * self.miss
            yield from self.move_to((x + ex, y + ey, z + 0.07), tol=0.006, jitter=False)
        yield from self.move_to((x, y, z + 0.04), tol=0.006, jitter=False)
        yield from self.move_to((x, y, z), tol=0.005, jitter=False, speed=0.5, max_steps=30)
        yield from self.set_grip(CLOSED, 6)
        yield from self.move_to((x, y, lift_z), tol=0.01, jitter=False)
        yield from self.pause()

    def grasp_body(self, name: str, lift_z: float = LIFT_Z) -> Skill:
        yield from self.grasp(self.env.body_pos(name), lift_z)

    def release_at(self, pos, lift_z: float = LIFT_Z) -> Skill:
        """Carry the held object above `pos` (x, y, centre z on arrival) and let go."""
        x, y, z = pos
        x, y = self.aimed(x, y)
        z = max(z + sc.GRASP_Z_ABOVE, sc.PALM_MIN_Z) + 0.005
        yield from self.move_to((x, y, lift_z), tol=0.008)
        if self.miss:  # 5 cm over the drop height: the held object clears bin walls
            ex, ey = self._miss_rng.uniform(-1, 1, 2) * self.miss
            yield from self.move_to((x + ex, y + ey, z + 0.05), tol=0.006, jitter=False)
            yield from self.move_to((x, y, z + 0.03), tol=0.006, jitter=False)
        yield from self.move_to((x, y, z), tol=0.006, jitter=False, speed=0.6, max_steps=40)
        yield from self.set_grip(OPEN, 5)
        yield from self.move_to((x, y, lift_z), tol=0.015, jitter=False)
        yield from self.pause()

    def press(self, name: str, lift_z: float = 0.16) -> Skill:
        """Press a button down with closed fingers and come back up."""
        x, y, z = self.env.body_pos(name)  # the cap's body, at rest
        x, y = self.aimed(x, y)
        yield from self.set_grip(CLOSED, 3)
        yield from self.move_to((x, y, lift_z), tol=0.01)
        yield from self.move_to((x, y, z + 0.13), tol=0.006, jitter=False)
        # fingertips touch the cap at z + 0.106; 14 mm further is past the 12 mm travel's limit
        yield from self.move_to((x, y, z + 0.092), tol=0.004, jitter=False, speed=0.4, max_steps=25)
        yield from self.move_to((x, y, lift_z), tol=0.015, jitter=False)

    def wander(self, steps: int, low=(-0.2, -0.15, 0.21), high=(0.2, 0.05, 0.28)) -> Skill:
        """Move between random waypoints for `steps` steps: time passes, nothing is revealed. The lowest
        palm height keeps the open fingers (8 cm long) over the covers' knobs (10 cm)."""
        end = self.env.step_count + int(steps)
        while self.env.step_count < end:
            target = self.rng.uniform(low, high)
            n = int(min(end - self.env.step_count, self.rng.integers(8, 30)))
            for a in self.move_to(target, max_steps=n, speed=self.style.speed * 0.6):
                yield a
            while self.env.step_count < end and self.rng.random() < 0.3:
                yield self._action(np.zeros(3), 0.0)

    def glide(self, start, end, steps: int) -> Skill:
        """Move the hand from `start` to `end` in exactly `steps` steps along a straight line, at
        constant speed (a still hold where they are equal), correcting drift: a wait that is the same
        in every episode, so that what follows it starts from one place, not from wherever a random
        wander ended (docs/experiments/2026-12-24-glide-waits.md)."""
        start, end = np.asarray(start, dtype=float), np.asarray(end, dtype=float)
        steps = max(1, int(steps))
        for i in range(1, steps + 1):
            target = start + (end - start) * i / steps
            yield self._action(0.5 * (target - self.env.hand_pos()), 1.0)
