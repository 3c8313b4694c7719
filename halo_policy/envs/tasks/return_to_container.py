"""ReturnToContainer: put the block in the sink, then back on the plate it was taken from."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from halo_policy.envs import scene as sc
from halo_policy.envs.base import Task
from halo_policy.envs.experts import ScriptedExpert
from halo_policy.envs.registry import register_task
from halo_policy.envs.tasks.common import (DISTRACTOR_COLOURS, check_positive, check_probability, check_ranges,
                                           in_disc, one_hot)

BLOCK_RGBA = (0.85, 0.1, 0.1, 1)
PLATE_COLOURS = DISTRACTOR_COLOURS + [(0.2, 0.6, 0.25, 1), (0.95, 0.55, 0.7, 1)]
# plates stand on fixed slots (which plate on which slot, and their colours, are drawn): wide enough
# that a block let go 3 cm off in x and y still rests on the plate
PLATE_RADIUS, PLATE_H, PLATE_Y = 0.065, 0.004, -0.07
# v1's sink is a flat mat without walls: the grasp in the sink meets no wall, however far off it is
# aimed (v0's walls stopped an open finger for a block dropped a few cm off; docs/failures.md)
SINK_XY, SINK_RADIUS = (0.0, 0.17), 0.11
SINK_FLOOR_Z = 0.004
CARRY_Z = 0.14  # palm height when carrying: clears the sink's low walls
# the block's centre counts as lifted 2.6 cm above its resting height: carried at CARRY_Z it rides at
# ~7.4 cm, and a policy that carries it a few mm lower (at 7 cm, the threshold of old) has still lifted it
REST_Z, LIFTED_Z, REST_SPEED = 0.035, 0.05, 0.03


@dataclass(frozen=True)
class ReturnToContainerConfig:
    num_plates: int = 3  # K plates the block may come from
    hold_steps: tuple[int, int] = (3, 8)  # robot still at the start, drawn per episode
    # wandering while the block sits in the sink: with the carry and the grasp, the block was last seen
    # on its plate further back than the local layers' window (64 control steps)
    delay_steps: tuple[int, int] = (40, 60)
    max_steps: int = 300
    # training split with a spurious cue: the source plate is the leftmost one with this probability,
    # another plate otherwise (docs/conditions.md); 0: the plate is drawn independently of the layout
    spurious: float = 0.0

    def __post_init__(self):
        check_positive(self, "num_plates", "max_steps")
        check_probability(self, "spurious")
        if not 2 <= self.num_plates <= 4:
            raise ValueError(f"num_plates must be between 2 and 4, got {self.num_plates}")
        check_ranges(self, "hold_steps", "delay_steps")


QUICK = ReturnToContainerConfig()
# paper: ~512 steps, i.e. ~64 memory strides
PAPER = ReturnToContainerConfig(hold_steps=(8, 16), delay_steps=(355, 415), max_steps=740)


@register_task("ReturnToContainer-v1", ReturnToContainerConfig, {"quick": QUICK, "paper": PAPER})
class ReturnToContainer(Task):
    """Relational memory: the block visits the sink and must go back to the plate it came from."""

    name = "ReturnToContainer-v1"
    memory_type = "relational"

    def build(self, scene: sc.Scene) -> None:
        K = self.config.num_plates
        self.slot_x = np.linspace(-0.17, 0.17, K) if K <= 3 else np.linspace(-0.24, 0.24, K)
        for i, x in enumerate(self.slot_x):
            scene.add_pad(f"plate{i}", (x, PLATE_Y, 0), PLATE_RADIUS, PLATE_COLOURS[i], height=PLATE_H)
        scene.add_pad("sink", (*SINK_XY, 0), SINK_RADIUS, (0.7, 0.72, 0.75, 1), height=SINK_FLOOR_Z)
        scene.add_cube("block", (0, PLATE_Y, PLATE_H + sc.CUBE_HALF), BLOCK_RGBA)

    def annotated_objects(self) -> list[str]:
        return ["block"] + [f"plate{i}" for i in range(self.config.num_plates)] + ["sink"]

    def initialize_episode(self, rng: np.random.Generator) -> None:
        env, K = self.env, self.config.num_plates
        slots = rng.permutation(K)  # plate i stands at slot slots[i]
        colours = rng.choice(len(PLATE_COLOURS), size=K, replace=False)
        self.plate_xy = np.zeros((K, 2))
        for i in range(K):
            xy = np.array((self.slot_x[slots[i]], PLATE_Y))
            self.plate_xy[i] = xy
            env.model.body_pos[env.model.body(f"plate{i}").id] = (*xy, 0)
            env.set_rgba(f"plate{i}", PLATE_COLOURS[colours[i]])
        self.sink_xy = np.asarray(SINK_XY)
        source = int(rng.integers(K))
        if self.config.spurious:
            leftmost = int(np.argmin(self.plate_xy[:, 0]))
            others = [i for i in range(K) if i != leftmost]
            source = leftmost if rng.random() < self.config.spurious else int(others[rng.integers(len(others))])
        # the plate's index names no colour or place (both are drawn per episode); its slot does
        self.hidden = {"source_plate": source, "num_plates": K, "source_slot": int(slots[source])}
        env.set_free_body("block", (*self.plate_xy[source], PLATE_H + sc.CUBE_HALF))  # centred, no yaw
        self.phase = 0  # 0 on its plate, 1 carried, 2 in the sink, 3 carried back, 4 placed
        self.placed: int | None = None

    def instruction(self) -> str:
        return "put the block in the sink, then put it back on the plate it came from"

    # --- state of the block ----------------------------------------------------------------------
    def _plate_under(self, pos) -> int | None:
        if pos[2] > REST_Z:
            return None
        return next((i for i, xy in enumerate(self.plate_xy) if in_disc(pos, xy, PLATE_RADIUS)), None)

    def _in_sink(self, pos) -> bool:
        return in_disc(pos, self.sink_xy, SINK_RADIUS) and bool(pos[2] < REST_Z + SINK_FLOOR_Z)

    def after_step(self, step: int) -> None:
        pos = self.env.body_pos("block")
        if self.phase in (0, 2) and pos[2] > LIFTED_Z:
            self.event("picked_from_plate" if self.phase == 0 else "picked_from_sink")
            self.phase += 1
        elif self.phase == 1 and self._in_sink(pos) and self.env.resting("block", REST_SPEED):
            self.event("placed_in_sink")
            self.phase = 2
        elif self.phase == 3 and self.env.resting("block", REST_SPEED):
            plate = self._plate_under(pos)
            if plate is not None:
                self.placed = plate
                self.phase = 4
                self.event(f"placed_on_plate{plate}")
                if plate != self.hidden["source_plate"]:
                    self.failed = True

    def success(self) -> bool:
        if self.placed != self.hidden["source_plate"]:
            return False
        return self._plate_under(self.env.body_pos("block")) == self.placed and self.env.resting("block", REST_SPEED)

    def decision_correct(self) -> bool | None:
        return None if self.placed is None else self.placed == self.hidden["source_plate"]

    memory_failure = "wrong container: placed on another plate"

    def oracle_features(self, step: int) -> np.ndarray:
        # where the source plate stands: its index alone says nothing a policy can see
        if "source_slot" not in self.hidden:
            raise ValueError("this ReturnToContainer episode records no 'source_slot' (collected before it was "
                             "recorded); collect the demonstrations again for the oracle policy")
        return one_hot(self.hidden["source_slot"])

    def spurious_agreement(self, positions) -> bool | None:
        xs = [positions[f"plate{i}"][0] for i in range(self.hidden["num_plates"])]
        return bool(int(np.argmin(xs)) == self.hidden["source_plate"])

    def milestones(self) -> list[tuple[str, bool]]:
        names = ("block grasp on the plate", "block placed in the sink", "block grasp in the sink",
                 "block placed on a plate")
        return [(name, self.phase > i) for i, name in enumerate(names)]

    def cue_visible(self, pixels) -> bool:
        # which plate it came from: seen only while the block sits on that plate, in view
        on_source = self._plate_under(self.env.body_pos("block")) == self.hidden["source_plate"]
        return bool(on_source and pixels["block"].sum() > 0)

    def guess_hidden(self, rng: np.random.Generator) -> dict:
        K = self.config.num_plates
        return {"source_plate": int(rng.integers(K)), "num_plates": K}

    def make_expert(self, rng, reactive: bool = False):
        return ReturnToContainerExpert(self.env, rng, reactive)


class ReturnToContainerExpert(ScriptedExpert):
    def script(self):
        task, c = self.task, self.task.config
        yield from self.hold(self.rng.integers(c.hold_steps[0], c.hold_steps[1] + 1))
        yield from self.grasp_body("block", lift_z=CARRY_Z)
        drop = task.sink_xy + self.rng.uniform(-0.02, 0.02, 2)
        yield from self.release_at((*drop, SINK_FLOOR_Z + sc.CUBE_HALF + 0.005), lift_z=CARRY_Z)
        yield from self.wander(self.rng.integers(c.delay_steps[0], c.delay_steps[1] + 1))
        yield from self.grasp_body("block", lift_z=CARRY_Z)
        self.mark_decision()
        plate = self.belief["source_plate"]
        goal = task.plate_xy[plate] + self.rng.uniform(-0.008, 0.008, 2)
        yield from self.release_at((*goal, PLATE_H + sc.CUBE_HALF + 0.004), lift_z=CARRY_Z)
        yield from self.hold(3)
