"""RetrieveObject: fetch the red block from under the cover it was seen going under."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from halo_policy.envs import scene as sc
from halo_policy.envs.base import Task
from halo_policy.envs.experts import ScriptedExpert
from halo_policy.envs.registry import register_task
from halo_policy.envs.tasks.common import (DISTRACTOR_COLOURS, check_positive, check_probability, check_ranges,
                                           in_disc, one_hot)

TARGET_RGBA = (0.85, 0.1, 0.1, 1)
COVER_HALF, COVER_HEIGHT, KNOB_HALF = 0.036, 0.07, 0.015
# fingertips stop 5 mm above the cover's top and close on the knob's upper part
KNOB_GRASP_Z = COVER_HEIGHT + 0.087 - sc.GRASP_Z_ABOVE
RAISED_Z = 0.10  # covers hover this high while the target is shown
SLOT_Y, ASIDE_DY = 0.06, 0.13
GOAL_XY, GOAL_RADIUS = (0.0, -0.16), 0.065  # a block let go 3 cm off in x and y still rests on it
CORNER_X, CORNER_Y = 0.26, -0.2  # where distractors not under a cover lie


@dataclass(frozen=True)
class RetrieveObjectConfig:
    num_slots: int = 2  # K places the target may be hidden
    show_steps: int = 15  # covers raised, target visible, robot still
    lower_steps: int = 12
    # time between hiding and retrieving, drawn per episode: the target was last seen further back than
    # the local layers' window (64 control steps)
    delay_steps: tuple[int, int] = (64, 80)
    max_distractors: int = 2
    max_steps: int = 320
    # training split with a spurious cue: distractor 0 lies in the front corner on the target's side
    # with this probability, on the other side otherwise (docs/conditions.md); 0: the usual layout
    spurious: float = 0.0

    def __post_init__(self):
        check_positive(self, "num_slots", "show_steps", "lower_steps", "max_steps")
        check_probability(self, "spurious")
        if not 2 <= self.num_slots <= 4:
            raise ValueError(f"num_slots must be between 2 and 4, got {self.num_slots}")
        check_ranges(self, "delay_steps")


QUICK = RetrieveObjectConfig()
# paper: ~512 steps, i.e. ~64 memory strides and ~192 entries with 2 cameras and actions
PAPER = RetrieveObjectConfig(show_steps=30, lower_steps=15, delay_steps=(330, 390), max_steps=800)


@register_task("RetrieveObject-v1", RetrieveObjectConfig, {"quick": QUICK, "paper": PAPER})
class RetrieveObject(Task):
    """Spatial memory: the red block is hidden under one of K covers; lift that one and fetch it."""

    name = "RetrieveObject-v1"
    memory_type = "spatial"

    @property
    def slot_x(self) -> np.ndarray:
        """x of each slot (from the config alone, so a replayed task without an env has it too)."""
        K = self.config.num_slots
        return np.linspace(-0.12, 0.12, K) if K == 2 else np.linspace(-0.2, 0.2, K)

    def build(self, scene: sc.Scene) -> None:
        scene.add_pad("goal", (*GOAL_XY, 0), GOAL_RADIUS, (0.2, 0.6, 0.25, 1))
        scene.add_cube("target", (0, SLOT_Y, sc.CUBE_HALF), TARGET_RGBA)
        for i, x in enumerate(self.slot_x):
            scene.add_cover(f"cover{i}", (x, SLOT_Y, RAISED_Z), COVER_HALF, COVER_HEIGHT, (0.55, 0.55, 0.6, 1),
                            knob_half=KNOB_HALF)
        for j in range(self.config.max_distractors):
            scene.add_cube(f"distractor{j}", (0.3 + 0.06 * j, 0.25, sc.CUBE_HALF), DISTRACTOR_COLOURS[j])

    def annotated_objects(self) -> list[str]:
        K = self.config.num_slots
        return ["target"] + [f"cover{i}" for i in range(K)] + [f"distractor{j}" for j in
                                                              range(self.config.max_distractors)]

    def initialize_episode(self, rng: np.random.Generator) -> None:
        env, K = self.env, self.config.num_slots
        slot = int(rng.integers(K))
        self.hidden = {"target_slot": slot, "num_slots": K}
        env.set_free_body("target", (self.slot_x[slot], SLOT_Y, sc.CUBE_HALF))
        for i, x in enumerate(self.slot_x):
            env.set_free_body(f"cover{i}", (x, SLOT_Y, RAISED_Z))
            env.data.mocap_pos[env.model.body(f"cover{i}_lowerer").mocapid[0]] = (x, SLOT_Y, RAISED_Z)
            env.data.eq_active[env.model.equality(f"cover{i}_hold").id] = 1
        # distractors: some under the other covers, the rest parked in the front corners
        free_slots = [i for i in range(K) if i != slot]
        rng.shuffle(free_slots)
        n = int(rng.integers(0, self.config.max_distractors + 1))
        corners = [(-CORNER_X, CORNER_Y), (CORNER_X, CORNER_Y)]
        for j in range(self.config.max_distractors):
            colour = DISTRACTOR_COLOURS[int(rng.integers(len(DISTRACTOR_COLOURS)))]
            env.set_rgba(f"distractor{j}", colour)
            if j >= n or (self.config.spurious and j > 0):  # the spurious split keeps the corners for distractor 0
                env.park(f"distractor{j}", slot=j)
            elif free_slots and rng.random() < 0.5:
                env.set_free_body(f"distractor{j}", (self.slot_x[free_slots.pop()], SLOT_Y, sc.CUBE_HALF))
            else:
                env.set_free_body(f"distractor{j}", (*corners[j % 2], sc.CUBE_HALF))
        if self.config.spurious:
            side = np.sign(self.slot_x[slot]) * (1 if rng.random() < self.config.spurious else -1)
            env.set_free_body("distractor0", (CORNER_X * side, CORNER_Y, sc.CUBE_HALF))
        self.lower_end = self.config.show_steps + self.config.lower_steps
        self.lifted: int | None = None
        self.uncovered = self.target_lifted = self.target_at_goal = False  # milestones after the lift

    def instruction(self) -> str:
        return "fetch the red block from where you saw it and put it on the green mat"

    def before_step(self, step: int) -> None:
        c, env = self.config, self.env
        if c.show_steps <= step < self.lower_end:
            frac = (step - c.show_steps + 1) / c.lower_steps
            z = RAISED_Z * (1 - frac) + 0.002 * frac
            for i in range(c.num_slots):
                env.data.mocap_pos[env.model.body(f"cover{i}_lowerer").mocapid[0], 2] = z
        elif step == self.lower_end:
            for i in range(c.num_slots):
                env.data.eq_active[env.model.equality(f"cover{i}_hold").id] = 0
            self.event("covers_lowered")

    def after_step(self, step: int) -> None:
        if step <= self.lower_end:
            return
        if self.lifted is None:
            for i in range(self.config.num_slots):
                if self.env.body_pos(f"cover{i}")[2] > 0.03:
                    self.lifted = i
                    self.event(f"lifted_cover{i}")
                    if i == self.hidden["target_slot"]:
                        self.event("target_cover_lifted")  # the red block is no longer hidden (VQA's phase)
                    else:
                        self.failed = True
            return
        target = self.env.body_pos("target")
        cover = self.env.body_pos(f"cover{self.lifted}")
        self.uncovered |= bool(np.linalg.norm(cover[:2] - target[:2]) > 2 * COVER_HALF)
        self.target_lifted |= bool(self.uncovered and target[2] > 0.03)
        self.target_at_goal |= bool(self.target_lifted and in_disc(target, GOAL_XY, GOAL_RADIUS))

    memory_failure = "wrong location: lifted the other cover"

    def oracle_features(self, step: int) -> np.ndarray:
        return one_hot(self.hidden["target_slot"])

    def spurious_agreement(self, positions) -> bool | None:
        d, x = positions["distractor0"], self.slot_x[self.hidden["target_slot"]]
        in_corner = abs(abs(d[0]) - CORNER_X) < 0.05 and abs(d[1] - CORNER_Y) < 0.05 and d[2] < 0.05
        return bool(np.sign(d[0]) == np.sign(x)) if in_corner and x != 0 else None

    def milestones(self) -> list[tuple[str, bool]]:
        return [("cover lift", self.lifted is not None), ("cover set aside", self.uncovered),
                ("block grasp", self.target_lifted), ("block carried to the mat", self.target_at_goal),
                ("block released on the mat", self.success())]

    def success(self) -> bool:
        pos = self.env.body_pos("target")
        return in_disc(pos, GOAL_XY, GOAL_RADIUS) and pos[2] < 0.03 and self.env.resting("target")

    def decision_correct(self) -> bool | None:
        return None if self.lifted is None else self.lifted == self.hidden["target_slot"]

    def cue_visible(self, pixels) -> bool:
        # where the target is: seen only while the target itself is visible to some camera
        return bool(pixels["target"].sum() > 0)

    def guess_hidden(self, rng: np.random.Generator) -> dict:
        return {"target_slot": int(rng.integers(self.config.num_slots)), "num_slots": self.config.num_slots}

    def make_expert(self, rng, reactive: bool = False):
        return RetrieveObjectExpert(self.env, rng, reactive)


class RetrieveObjectExpert(ScriptedExpert):
    def script(self):
        task = self.task
        # stay still until the covers are down, or the arm's motion would leak the answer
        yield from self.hold(task.lower_end + 2)
        lo, hi = task.config.delay_steps
        yield from self.wander(self.rng.integers(lo, hi + 1))
        self.mark_decision()
        slot = self.belief["target_slot"]
        x = task.slot_x[slot]
        yield from self.grasp((x, SLOT_Y, KNOB_GRASP_Z), lift_z=0.22)
        yield from self.release_at((x, SLOT_Y + ASIDE_DY, KNOB_GRASP_Z + 0.01), lift_z=0.22)
        yield from self.grasp((x, SLOT_Y, sc.CUBE_HALF), lift_z=0.16)
        yield from self.release_at((*GOAL_XY, sc.CUBE_HALF + 0.01), lift_z=0.16)
        yield from self.hold(3)
