"""StoreNObjects: put exactly N of the M blocks into an opaque bin, then press the button."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from halo_policy.envs import scene as sc
from halo_policy.envs.base import Task
from halo_policy.envs.experts import OPEN, ScriptedExpert, Skill
from halo_policy.envs.registry import register_task
from halo_policy.envs.tasks.common import DISTRACTOR_COLOURS, check_positive, check_probability, check_ranges

BIN_XY, BIN_HALF, BIN_WALL_H, BIN_FLOOR_Z = (0.19, 0.2), 0.075, 0.10, 0.004
BIN_RGBA = (0.42, 0.42, 0.46, 1)
BUTTON_XY, BUTTON_RGBA = (-0.21, -0.1), (0.85, 0.15, 0.15, 1)
CUBE_AREA = ((-0.06, -0.21), (0.3, 0.07))  # (x, y) low and high corners of the start area
MIN_SPACING = 0.09  # between cube centres: an open finger never touches a neighbour
DROP_SPOTS = np.array([(-0.03, -0.03), (0.03, -0.03), (-0.03, 0.03), (0.03, 0.03)])
CARRY_Z = 0.20  # palm height with a block: fingertips clear the bin's tall walls
DROP_PALM_Z = BIN_WALL_H + 0.012 + 0.006  # the palm's underside just above the walls
PART_OPEN = -0.55  # gripper command for a finger gap of ~7 cm: the block falls, the fingers miss the walls
# after storing, the hand waits over the front of the table, where the walls hide the bin's floor
WAIT_LOW, WAIT_HIGH = (-0.12, -0.14, 0.15), (0.12, -0.03, 0.20)
CYCLE_EST, PRESS_EST = 75, 40  # steps of one pick-and-store cycle and of the press, for pacing


@dataclass(frozen=True)
class StoreNObjectsConfig:
    # N, drawn per episode; N >= 2 so that a wrong guess of M always stops early or late
    num_to_store: tuple[int, ...] = (2, 3)
    extra_objects: tuple[int, ...] = (1, 2)  # M - N, drawn per episode
    hold_steps: tuple[int, int] = (2, 5)  # robot still at the start
    gap_steps: tuple[int, int] = (2, 8)  # wandering after each stored block, before deciding
    target_steps: int = 0  # if > 0, gaps are stretched so the expert's episode lasts about this long
    max_steps: int = 600
    # training split with a spurious cue: with this probability there is no extra block, so the table
    # is empty exactly when N are stored (docs/conditions.md); 0: always 1-2 extra blocks
    spurious: float = 0.0

    def __post_init__(self):
        check_positive(self, "max_steps")
        check_probability(self, "spurious")
        if not self.num_to_store or min(self.num_to_store) < 1:
            raise ValueError(f"num_to_store must be a non-empty tuple of counts >= 1, got {self.num_to_store}")
        if not self.extra_objects or min(self.extra_objects) < 1:
            raise ValueError(f"extra_objects must be a non-empty tuple of counts >= 1, got {self.extra_objects}")
        if max(self.num_to_store) + max(self.extra_objects) > 8:
            raise ValueError("num_to_store + extra_objects must be at most 8 blocks, got "
                             f"{max(self.num_to_store) + max(self.extra_objects)}")
        check_ranges(self, "hold_steps", "gap_steps")
        if self.target_steps < 0:
            raise ValueError(f"target_steps must be >= 0, got {self.target_steps}")

    @property
    def max_objects(self) -> int:
        return max(self.num_to_store) + max(self.extra_objects)


QUICK = StoreNObjectsConfig()
# paper: ~2048 steps, i.e. ~256 memory strides and ~768 entries with 2 cameras and actions
PAPER = StoreNObjectsConfig(num_to_store=(2, 3, 4), extra_objects=(1, 2, 3), hold_steps=(10, 20),
                            gap_steps=(20, 40), target_steps=2048, max_steps=2900)


@register_task("StoreNObjects-v0", StoreNObjectsConfig, {"quick": QUICK, "paper": PAPER})
class StoreNObjects(Task):
    """Counting memory: store N of M identical blocks in an opaque bin, then press the button."""

    name = "StoreNObjects-v0"
    memory_type = "counting"

    def build(self, scene: sc.Scene) -> None:
        scene.add_bin("bin", (*BIN_XY, 0), BIN_HALF, BIN_WALL_H, BIN_RGBA)
        scene.add_button("button", (*BUTTON_XY, 0), BUTTON_RGBA)
        for j in range(self.config.max_objects):
            scene.add_cube(f"cube{j}", (0.3, 0.3 - 0.05 * j, sc.CUBE_HALF), DISTRACTOR_COLOURS[0])

    def annotated_objects(self) -> list[str]:
        return [f"cube{j}" for j in range(self.config.max_objects)] + ["bin", "button"]

    def initialize_episode(self, rng: np.random.Generator) -> None:
        env, c = self.env, self.config
        N = int(rng.choice(c.num_to_store))
        M = N + int(rng.choice(c.extra_objects))
        if c.spurious and rng.random() < c.spurious:
            M = N
        self.hidden = {"num_objects": M, "num_to_store": N}
        self.bin_xy = np.asarray(BIN_XY) + rng.uniform(-1, 1, 2) * (0.03, 0.01)
        env.model.body_pos[env.model.body("bin").id] = (*self.bin_xy, 0)
        self.button_xy = np.asarray(BUTTON_XY) + rng.uniform(-1, 1, 2) * (0.03, 0.05)
        env.model.body_pos[env.model.body("button_base").id] = (*self.button_xy, 0)
        self.button_qadr = env.model.joint("button_joint").qposadr[0]
        colour = DISTRACTOR_COLOURS[int(rng.integers(len(DISTRACTOR_COLOURS)))]
        xy = self._scatter(rng, M)
        for j in range(c.max_objects):
            env.set_rgba(f"cube{j}", colour)
            if j < M:
                yaw = rng.uniform(-0.4, 0.4)
                env.set_free_body(f"cube{j}", (*xy[j], sc.CUBE_HALF), (np.cos(yaw / 2), 0, 0, np.sin(yaw / 2)))
            else:
                env.park(f"cube{j}", slot=j)
        self.cubes = [f"cube{j}" for j in range(M)]
        self.stored: set[str] = set()
        self.pressed_count: int | None = None  # blocks in the bin when the button went down

    @staticmethod
    def _scatter(rng, n: int) -> list[np.ndarray]:
        while True:  # rejection sampling; the area holds many more than 8 blocks at this spacing
            pts: list[np.ndarray] = []
            for _ in range(200):
                p = rng.uniform(*CUBE_AREA)
                if all(np.linalg.norm(p - q) >= MIN_SPACING for q in pts):
                    pts.append(p)
                    if len(pts) == n:
                        return pts

    def instruction(self) -> str:
        n = self.hidden["num_to_store"]
        return f"put {n} block{'s' if n > 1 else ''} in the bin, then press the button"

    # --- scene state ---------------------------------------------------------------------------
    def in_bin(self, name: str) -> bool:
        pos = self.env.body_pos(name)
        return bool(np.all(np.abs(pos[:2] - self.bin_xy) < BIN_HALF) and pos[2] < BIN_WALL_H)

    def on_table(self) -> list[str]:
        """Blocks still out on the table (what the robot can see without remembering)."""
        return [n for n in self.cubes if not self.in_bin(n) and self.env.body_pos(n)[2] < 0.06]

    def after_step(self, step: int) -> None:
        env = self.env
        for n in self.cubes:
            if n not in self.stored and self.in_bin(n) and self.env.resting(n):
                self.stored.add(n)
                self.event("stored_block")
        if self.pressed_count is None and env.data.qpos[self.button_qadr] < sc.BUTTON_PRESSED_Q:
            self.pressed_count = sum(self.in_bin(n) for n in self.cubes)
            self.event("button_pressed")
            self.failed = self.pressed_count != self.hidden["num_to_store"]

    def success(self) -> bool:
        return self.pressed_count is not None and self.pressed_count == self.hidden["num_to_store"]

    def decision_correct(self) -> bool | None:
        return None if self.pressed_count is None else self.success()

    memory_failure = "wrong count: pressed the button with another number stored"

    def oracle_features(self, step: int) -> np.ndarray:
        n, stored = self.hidden["num_to_store"], len(self.events_before("stored_block", step))
        return np.array([stored / 4, (n - stored) / 4, float(stored >= n), 0.0], np.float32)

    def milestones(self) -> list[tuple[str, bool]]:
        n, stored = self.hidden["num_to_store"], len(self.stored)
        return [(f"block {i + 1} stored", stored > i) for i in range(n)] + [
            ("button press", self.pressed_count is not None)]

    def memory_failure_pending(self) -> bool:
        return sum(self.in_bin(n) for n in self.cubes) > self.hidden["num_to_store"]  # kept storing

    def spurious_agreement(self, positions) -> bool | None:
        return self.hidden["num_objects"] == self.hidden["num_to_store"]

    def cue_visible(self, pixels) -> bool:
        # how many are stored: seen only while some block inside the bin is in view
        return any(pixels[n].sum() > 0 for n in self.cubes if self.in_bin(n))

    def guess_hidden(self, rng: np.random.Generator) -> dict:
        N = self.hidden["num_to_store"]  # given by the instruction; the initial count is guessed
        return {"num_objects": N + int(rng.choice(self.config.extra_objects)), "num_to_store": N}

    def make_expert(self, rng, reactive: bool = False):
        return StoreNObjectsExpert(self.env, rng, reactive)


class StoreNObjectsExpert(ScriptedExpert):
    def script(self):
        task, c = self.task, self.task.config
        N, M = self.belief["num_to_store"], self.belief["num_objects"]
        yield from self.hold(self.rng.integers(c.hold_steps[0], c.hold_steps[1] + 1))
        stored = 0
        while True:
            if stored:  # back over the front of the table, let time pass, then decide from memory
                yield from self.move_to(self.rng.uniform(WAIT_LOW, WAIT_HIGH), tol=0.02)
                yield from self.wander(self._gap(stored, N), WAIT_LOW, WAIT_HIGH)
                self.mark_decision()
            remaining = task.on_table()  # seen; how many went into the bin must be remembered
            if not remaining or (stored and M - len(remaining) >= N):
                break
            yield from self.grasp_body(remaining[self.rng.integers(len(remaining))], lift_z=CARRY_Z)
            spot = task.bin_xy + DROP_SPOTS[stored % 4] + self.rng.uniform(-0.005, 0.005, 2)
            yield from self.drop_into(spot)
            stored += 1
        yield from self.press("button")
        yield from self.hold(3)

    def drop_into(self, xy) -> Skill:
        """Lower the held block into the bin, palm just above the walls, and open the fingers only
        part way, so they stay clear of the walls; the block drops ~5 cm onto the floor."""
        yield from self.move_to((*xy, CARRY_Z), tol=0.008)
        yield from self.move_to((*xy, DROP_PALM_Z), tol=0.006, jitter=False, speed=0.6, max_steps=40)
        yield from self.set_grip(PART_OPEN, 3)
        yield from self.move_to((*xy, CARRY_Z), tol=0.015, jitter=False)
        # out over the front wall before going down, or the fingers catch on it
        self.grip = OPEN
        yield from self.move_to((xy[0], self.task.bin_xy[1] - BIN_HALF - 0.05, CARRY_Z), tol=0.02)
        yield from self.pause()

    def _gap(self, stored: int, planned: int) -> int:
        c = self.task.config
        gap = int(self.rng.integers(c.gap_steps[0], c.gap_steps[1] + 1))
        if c.target_steps:  # spread what is left of the target length over the gaps still to come
            cycles = max(0, planned - stored)
            spare = c.target_steps - self.env.step_count - cycles * CYCLE_EST - PRESS_EST - gap * (cycles + 1)
            gap += max(0, int(spare / (cycles + 1) * self.rng.uniform(0.9, 1.1)))
        return gap
