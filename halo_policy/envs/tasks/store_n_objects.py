"""StoreNObjects: put exactly N of the M blocks into an opaque bin, then press the button."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from halo_policy.envs import scene as sc
from halo_policy.envs.base import Task
from halo_policy.envs.experts import OPEN, ScriptedExpert, Skill
from halo_policy.envs.registry import register_task
from halo_policy.envs.tasks.common import DISTRACTOR_COLOURS, check_positive, check_probability, check_ranges, one_hot

# the 'bin' is a chute (scene.add_chute): a block let go over its hole falls under the table, where
# no camera sees it, so the count stored must be remembered, not looked up
BIN_XY = (0.19, 0.2)
BUTTON_XY, BUTTON_RGBA = (-0.22, -0.1), (0.85, 0.15, 0.15, 1)
# the button counts as pressed 3 mm down its 12 mm travel (the scene's buttons: 8 mm). halo, trained
# with rotary time codes, stored the two blocks and then pushed the button's centre only 4 mm down in
# 28 of 50 episodes, which did not count (docs/experiments/2026-12-24-time-codes.md)
PRESSED_Q = -0.003
# the blocks start on grid cells sc.GRASP_CLEARANCE apart (no jitter, no yaw): an open finger 3 cm off
# never touches a neighbour, and the hole and the button stay clear too. M blocks fill the first M
# cells, farthest from the hole first, and the expert stores the one nearest the hole: what is left is
# again the first cells, the layout of an episode that began with fewer blocks, so the table does not
# tell how many went in; and a policy learns 5 grasp places, not a block anywhere on a 9-cell grid
CELLS = sorted(((x, y) for y in (-0.22, -0.09, 0.04) for x in (-0.07, 0.06, 0.19)),
               key=lambda c: -float(np.hypot(c[0] - BIN_XY[0], c[1] - BIN_XY[1])))
CARRY_Z = 0.16  # palm height with a block
DROP_PALM_Z = 0.13  # let go here: the block's bottom ~6 cm over the hole
# after storing, the hand glides over the front of the table from WAIT_START to WAIT_END (the same
# way after every block, so the path tells how far the wait has gone, not how many are stored)
WAIT_START, WAIT_END = (-0.10, -0.05, 0.18), (0.10, -0.11, 0.18)
CYCLE_EST, PRESS_EST = 60, 40  # steps of one pick-and-store cycle and of the press, for pacing


@dataclass(frozen=True)
class StoreNObjectsConfig:
    # N, drawn per episode; N >= 2 so that a wrong guess of M always stops early or late
    # quick: N = 2 always, two grasps per episode; the memory question is M, which 1-3 extra blocks hide
    num_to_store: tuple[int, ...] = (2,)
    extra_objects: tuple[int, ...] = (1, 2, 3)  # M - N, drawn per episode
    hold_steps: tuple[int, int] = (2, 5)  # robot still at the start
    # waiting after each stored block, before deciding: longer than the local layers' window
    # (64 control steps at either preset), so the last store is remembered, not seen in the recent past
    gap_steps: tuple[int, int] = (68, 80)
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
        if max(self.num_to_store) + max(self.extra_objects) > len(CELLS):
            raise ValueError(f"num_to_store + extra_objects must be at most {len(CELLS)} blocks, got "
                             f"{max(self.num_to_store) + max(self.extra_objects)}")
        check_ranges(self, "hold_steps", "gap_steps")
        if self.target_steps < 0:
            raise ValueError(f"target_steps must be >= 0, got {self.target_steps}")

    @property
    def max_objects(self) -> int:
        return max(self.num_to_store) + max(self.extra_objects)


QUICK = StoreNObjectsConfig(max_steps=500)
# paper: ~2048 steps, i.e. ~256 memory strides and ~768 entries with 2 cameras and actions
PAPER = StoreNObjectsConfig(num_to_store=(2, 3, 4), extra_objects=(1, 2, 3), hold_steps=(10, 20),
                            gap_steps=(68, 90), target_steps=2048, max_steps=2900)


@register_task("StoreNObjects-v1", StoreNObjectsConfig, {"quick": QUICK, "paper": PAPER})
class StoreNObjects(Task):
    """Counting memory: drop N of M identical blocks into a chute that hides them, then press the button."""

    name = "StoreNObjects-v1"
    memory_type = "counting"

    def build(self, scene: sc.Scene) -> None:
        scene.add_chute("bin", BIN_XY, sc.CHUTE_HALF)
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
        self.bin_xy, self.button_xy = np.asarray(BIN_XY), np.asarray(BUTTON_XY)
        self.button_qadr = env.model.joint("button_joint").qposadr[0]
        colour = DISTRACTOR_COLOURS[int(rng.integers(len(DISTRACTOR_COLOURS)))]
        for j in range(c.max_objects):
            env.set_rgba(f"cube{j}", colour)
            if j < M:
                env.set_free_body(f"cube{j}", (*CELLS[j], sc.CUBE_HALF))
            else:
                env.park(f"cube{j}", slot=j)
        self.cubes = [f"cube{j}" for j in range(M)]
        self.stored: set[str] = set()
        self.pressed_count: int | None = None  # blocks in the bin when the button went down

    def instruction(self) -> str:
        n = self.hidden["num_to_store"]
        return f"put {n} block{'s' if n > 1 else ''} in the bin, then press the button"

    # --- scene state ---------------------------------------------------------------------------
    def in_bin(self, name: str) -> bool:
        return sc.in_chute(self.env.body_pos(name), self.bin_xy)

    def on_table(self) -> list[str]:
        """Blocks still out on the table (what the robot can see without remembering)."""
        return [n for n in self.cubes if not self.in_bin(n) and self.env.body_pos(n)[2] < 0.06]

    def after_step(self, step: int) -> None:
        env = self.env
        for n in self.cubes:
            if n not in self.stored and self.in_bin(n) and self.env.resting(n):
                self.stored.add(n)
                self.event("stored_block")
        if self.pressed_count is None and env.data.qpos[self.button_qadr] < PRESSED_Q:
            self.pressed_count = sum(self.in_bin(n) for n in self.cubes)
            self.event("button_pressed")
            self.failed = self.pressed_count != self.hidden["num_to_store"]

    def success(self) -> bool:
        return self.pressed_count is not None and self.pressed_count == self.hidden["num_to_store"]

    def decision_correct(self) -> bool | None:
        return None if self.pressed_count is None else self.success()

    memory_failure = "wrong count: pressed the button with another number stored"

    def oracle_features(self, step: int) -> np.ndarray:
        # how many are still to store (3: three or more), one-hot: index 0 says press the button now.
        # One-hot as CollabStore's, whose oracle, told scaled counts, took 0.36 of its decisions right
        n, stored = self.hidden["num_to_store"], len(self.events_before("stored_block", step))
        return one_hot(min(max(n - stored, 0), 3))

    def milestones(self) -> list[tuple[str, bool]]:
        n, stored = self.hidden["num_to_store"], len(self.stored)
        return [(f"block {i + 1} stored", stored > i) for i in range(n)] + [
            ("button press", self.pressed_count is not None)]

    def memory_failure_pending(self) -> bool:
        return sum(self.in_bin(n) for n in self.cubes) > self.hidden["num_to_store"]  # kept storing

    def spurious_agreement(self, positions) -> bool | None:
        return self.hidden["num_objects"] == self.hidden["num_to_store"]

    def cue_visible(self, pixels) -> bool:
        # how many are stored: seen only while a block going in (over the hole, or sliding down the
        # chute before the table hides it) is in view
        return any(pixels[n].sum() > 0 for n in self.cubes
                   if self.in_bin(n) or sc.over_hole(self.env.body_pos(n), self.bin_xy))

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
                yield from self.move_to(WAIT_START, tol=0.01)
                yield from self.glide(WAIT_START, WAIT_END, self._gap(stored, N))
                self.mark_decision()
            remaining = task.on_table()  # seen; how many went into the bin must be remembered
            if not remaining or (stored and M - len(remaining) >= N):
                break
            # the block nearest the hole: a rule the policy can see. A random pick among identical
            # blocks made the demonstrations multimodal, and a policy regressing them (l1) closed
            # its fingers between two blocks (the v1 oracle: 43 of 50 episodes missed a block)
            nearest = min(remaining, key=lambda n: float(np.linalg.norm(self.env.body_pos(n)[:2] - task.bin_xy)))
            yield from self.grasp_body(nearest, lift_z=CARRY_Z)
            yield from self.drop_into(task.bin_xy + self.rng.uniform(-0.01, 0.01, 2))
            stored += 1
        yield from self.press("button")
        yield from self.hold(3)

    def drop_into(self, xy) -> Skill:
        """Let the held block fall into the chute from a few centimetres over its hole."""
        xy = self.aimed(*xy)
        yield from self.move_to((*xy, CARRY_Z), tol=0.008)
        yield from self.move_to((*xy, DROP_PALM_Z), tol=0.006, jitter=False, speed=0.6, max_steps=30)
        yield from self.set_grip(OPEN, 4)
        yield from self.move_to((*xy, CARRY_Z), tol=0.015, jitter=False)
        yield from self.pause()

    def _gap(self, stored: int, planned: int) -> int:
        c = self.task.config
        gap = int(self.rng.integers(c.gap_steps[0], c.gap_steps[1] + 1))
        if c.target_steps:  # spread what is left of the target length over the gaps still to come
            cycles = max(0, planned - stored)
            spare = c.target_steps - self.env.step_count - cycles * CYCLE_EST - PRESS_EST - gap * (cycles + 1)
            gap += max(0, int(spare / (cycles + 1) * self.rng.uniform(0.9, 1.1)))
        return gap
