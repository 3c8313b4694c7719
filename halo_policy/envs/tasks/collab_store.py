"""CollabStore: a partner stores some purple blocks; complete them to `total`, then add the green one."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from halo_policy.envs import scene as sc
from halo_policy.envs.base import MAX_DELTA, SETPOINT_LEAD, Task
from halo_policy.envs.experts import ScriptedExpert
from halo_policy.envs.registry import register_task
from halo_policy.envs.tasks.common import check_positive, check_probability, check_ranges, one_hot

PURPLE, GREEN = (0.55, 0.2, 0.75, 1), (0.15, 0.7, 0.2, 1)
# the 'bin' is a chute (scene.add_chute): what the partner and the robot drop in falls under the table,
# out of every camera's view, so how many went in must be remembered
BIN_XY = (0.14, 0.08)
RELEASE_Z, CARRY_Z = 0.08, 0.16  # block centre when let go over the hole; palm height when carrying
PARTNER_LIFT_Z, PICK_Z = 0.24, 0.14  # the partner's carrying height; the robot's over its own pile
MAX_PILE = 4  # with the green block, five of the six cells: the spurious split keeps one free for it
# the robot's pile: grid cells sc.GRASP_CLEARANCE apart, no jitter, one block (or the green one) each,
# farthest from the hole first. The n purple blocks fill the first n cells and the green one the next,
# and the expert stores the purple nearest the hole: a policy learns a few grasp places, not a block
# anywhere on the grid (StoreNObjects does the same)
PILE_CELLS = sorted(((x, y) for x in (-0.32, -0.19) for y in (-0.22, -0.09, 0.04)),
                    key=lambda c: -float(np.hypot(c[0] - BIN_XY[0], c[1] - BIN_XY[1])))
PARTNER_HOME = np.array([0.40, 0.20, 0.30])  # its mount; it reaches x 0.0 .. 0.8
PARK = np.array([0.62, 0.20, 0.32])  # out of both cameras' views, like its supply on the shelf
SUPPLY_X, SUPPLY_Y = 0.62, (0.10, 0.20, 0.30)
WATCH = np.array([-0.17, -0.12, 0.26])  # the robot waits here, away from the partner's path
WAIT_END = np.array([-0.25, -0.05, 0.22])  # then glides here from WATCH, the same way every episode


@dataclass(frozen=True)
class CollabStoreConfig:
    total: int = 3  # purple blocks wanted in the bin; the partner stores 1..total of them
    pile_size: tuple[int, int] = (2, 4)  # the robot's purple blocks, drawn per episode
    partner_delay: tuple[int, int] = (0, 5)  # steps before the partner starts
    partner_pause: tuple[int, int] = (0, 4)  # steps the partner rests after each block
    # steps the robot idles after the partner has gone: the partner's last block went in further back
    # than the local layers' window (64 control steps)
    robot_wait: tuple[int, int] = (56, 72)
    max_steps: int = 800
    # training split with a spurious cue: with this probability the green block starts in pile cell
    # number P (the partner's count), elsewhere otherwise (docs/conditions.md); 0: a random cell
    spurious: float = 0.0

    def __post_init__(self):
        check_positive(self, "max_steps")
        check_probability(self, "spurious")
        if not 2 <= self.total <= 3:
            raise ValueError(f"total must be 2 or 3 (the partner's supply holds three blocks), got {self.total}")
        if not self.total - 1 <= self.pile_size[0] <= self.pile_size[1] <= MAX_PILE:
            raise ValueError(f"pile_size must be a (low, high) pair in [{self.total - 1}, {MAX_PILE}], "
                             f"got {self.pile_size}")
        check_ranges(self, "partner_delay", "partner_pause", "robot_wait")


QUICK = CollabStoreConfig()
# paper: ~2048 steps, the partner and the robot idle between moves
PAPER = CollabStoreConfig(partner_delay=(100, 300), partner_pause=(60, 200), robot_wait=(1000, 1400),
                          max_steps=3000)


@register_task("CollabStore-v1", CollabStoreConfig, {"quick": QUICK, "paper": PAPER})
class CollabStore(Task):
    """Counting memory: the partner stores P purple blocks; add total - P, then the green block."""

    name = "CollabStore-v1"
    memory_type = "counting"

    def build(self, scene: sc.Scene) -> None:
        scene.bodies.append('<body name="shelf" pos="0.64 0.2 -0.02"><geom name="shelf" type="box" '
                            'size="0.14 0.22 0.02" rgba="0.5 0.45 0.4 1"/></body>')  # beside the table
        scene.add_gripper("partner", PARTNER_HOME, cameras=False)
        scene.add_chute("bin", BIN_XY, sc.CHUTE_HALF)
        for i in range(self.config.total):
            scene.add_cube(f"pblock{i}", (SUPPLY_X, SUPPLY_Y[i], sc.CUBE_HALF), PURPLE)
        for j in range(MAX_PILE):
            scene.add_cube(f"rblock{j}", (-0.4, 0.35 - 0.05 * j, sc.CUBE_HALF), PURPLE)
        scene.add_cube("green", (-0.45, 0.3, sc.CUBE_HALF), GREEN)

    def annotated_objects(self) -> list[str]:
        return (["bin", "green"] + [f"pblock{i}" for i in range(self.config.total)]
                + [f"rblock{j}" for j in range(MAX_PILE)])

    def initialize_episode(self, rng: np.random.Generator) -> None:
        env, c = self.env, self.config
        self.bin_xy = np.asarray(BIN_XY)
        P = int(rng.integers(1, c.total + 1))
        self.hidden = {"partner_blocks": P, "total": c.total}
        # the partner makes `total` trips to the bin, the same way every episode; P of them (drawn)
        # carry a purple block from its supply, the others come with empty fingers. It leaves at a
        # step that does not tell P: when it made P trips, a rule reading only the robot's decision
        # step told P in 1.00 of the expert's decisions (benchmarks/bench_clock_shortcut.py)
        self.carried = sorted(int(i) for i in rng.choice(c.total, P, replace=False))
        for i in range(c.total):
            if i in self.carried:
                env.set_free_body(f"pblock{i}", (SUPPLY_X, SUPPLY_Y[i], sc.CUBE_HALF))
            else:
                env.park(f"pblock{i}", slot=MAX_PILE + i)
        n = int(rng.integers(c.pile_size[0], c.pile_size[1] + 1))
        cells = list(range(n + 1))
        if c.spurious:  # the green block (last) goes to cell P - 1, or away from it
            agree = rng.random() < c.spurious
            rest = [k for k in range(len(PILE_CELLS)) if k != P - 1]
            cells = rest[:n] + [P - 1] if agree else rest[: n + 1]
        self.pile = [f"rblock{j}" for j in range(n)]
        self.purples = [f"pblock{i}" for i in range(c.total)] + self.pile
        for k, body in enumerate(self.pile + ["green"]):
            x, y = PILE_CELLS[cells[k]]
            env.set_free_body(body, (x, y, sc.CUBE_HALF))
        for j in range(n, MAX_PILE):  # unused this episode
            env.park(f"rblock{j}", slot=j)
        # the partner starts parked, fingers open
        d = env.data
        for a, v in zip("xyz", PARK - PARTNER_HOME):
            d.qpos[env.model.joint(f"partner_{a}").qposadr[0]] = v
        for s in ("left", "right"):
            d.qpos[env.model.joint(f"partner_finger_{s}").qposadr[0]] = -sc.FINGER_OPEN
        self.p_set, self.p_grip = PARK.copy(), -1.0
        self._drive_partner()
        self.partner = self.partner_script(rng)
        self.partner_done, self.stored = False, set()

    def instruction(self) -> str:
        return (f"your partner put some purple blocks in the bin: add purple blocks until there are "
                f"{self.config.total}, then add the green block")

    # --- the scripted partner (driven here: the env only drives the robot's gripper) -------------
    def _drive_partner(self) -> None:
        d = self.env.data
        d.ctrl[[self.env.model.actuator(f"partner_{a}").id for a in "xyz"]] = self.p_set - PARTNER_HOME
        for s in ("left", "right"):
            d.ctrl[self.env.model.actuator(f"partner_finger_{s}").id] = -sc.FINGER_OPEN * (1 - self.p_grip) / 2

    def _goto(self, target, speed: float, tol: float = 0.005, max_steps: int = 150):
        target = np.asarray(target, dtype=float)
        for _ in range(max_steps):
            pos = self.env.body_pos("partner")
            if np.linalg.norm(target - pos) < tol:
                return
            step = np.clip(target - self.p_set, -speed * MAX_DELTA, speed * MAX_DELTA)
            self.p_set = np.clip(self.p_set + step, pos - SETPOINT_LEAD, pos + SETPOINT_LEAD)
            yield

    def _grip(self, grip: float, steps: int):
        self.p_grip = grip
        for _ in range(steps):
            yield

    def partner_script(self, rng):
        c = self.config
        speed = rng.uniform(1.0, 1.3)
        yield from self._grip(-1.0, int(rng.integers(c.partner_delay[0], c.partner_delay[1] + 1)))
        for i in range(c.total):  # to each supply place, whether a block lies there or not
            x, y = SUPPLY_X, SUPPLY_Y[i]
            yield from self._goto((x, y, PARTNER_LIFT_Z), speed, tol=0.02)
            yield from self._goto((x, y, sc.PALM_MIN_Z), speed * 0.8)
            # an empty trip keeps its fingers open for as long (closed on nothing, they jammed shut)
            yield from self._grip(1.0 if i in self.carried else -1.0, 5)
            yield from self._goto((x, y, PARTNER_LIFT_Z), speed, tol=0.02)
            bx, by = self.bin_xy + rng.uniform(-0.01, 0.01, 2)
            yield from self._goto((bx, by, PARTNER_LIFT_Z), speed, tol=0.006)
            yield from self._goto((bx, by, RELEASE_Z + sc.GRASP_Z_ABOVE), speed * 0.8)
            yield from self._grip(-1.0, 4)
            yield from self._goto((bx, by, PARTNER_LIFT_Z), speed, tol=0.02)
            yield from self._grip(-1.0, int(rng.integers(c.partner_pause[0], c.partner_pause[1] + 1)))
        yield from self._goto(PARK, speed, tol=0.02)
        self.partner_done = True
        self.event("partner_gone")

    def before_step(self, step: int) -> None:
        next(self.partner, None)
        self._drive_partner()

    # --- bookkeeping -----------------------------------------------------------------------------
    def in_bin(self, body: str) -> bool:
        return sc.in_chute(self.env.body_pos(body), self.bin_xy)

    def purple_in_bin(self) -> int:
        return sum(self.in_bin(b) for b in self.purples)

    def after_step(self, step: int) -> None:
        for b in self.purples + ["green"]:
            if b not in self.stored and self.in_bin(b):
                self.stored.add(b)
                self.event({"p": "partner_stored_block", "r": "robot_stored_block"}.get(b[0], "green_stored"))
                if b == "green":
                    self.failed = not self.decision_correct()  # the green block ends the episode

    def success(self) -> bool:
        return "green" in self.stored and not self.failed

    def decision_correct(self) -> bool | None:
        return None if "green" not in self.stored else self.purple_in_bin() == self.config.total

    memory_failure = "wrong count: stored the green block with another number of purple ones in"

    def oracle_features(self, step: int) -> np.ndarray:
        # how many purple blocks are still to add, one-hot: index 0 says the green block now. As scaled
        # counts (partner / total, robot / total) the v1 oracle took 0.36 of its decisions right
        total, partner = self.config.total, self.hidden["partner_blocks"]
        robot = len(self.events_before("robot_stored_block", step))
        return one_hot(min(max(total - partner - robot, 0), 3))

    def milestones(self) -> list[tuple[str, bool]]:
        robot = sum(b in self.stored for b in self.pile)
        need = self.config.total - self.hidden["partner_blocks"]
        return [(f"purple block {i + 1} stored", robot > i) for i in range(need)] + [
            ("green block stored", "green" in self.stored)]

    def memory_failure_pending(self) -> bool:
        return self.purple_in_bin() > self.config.total  # kept storing past the total

    def spurious_agreement(self, positions) -> bool | None:
        g = positions["green"][:2]
        cell = int(np.argmin([np.hypot(g[0] - x, g[1] - y) for x, y in PILE_CELLS]))
        return cell == self.hidden["partner_blocks"] - 1

    def cue_visible(self, pixels) -> bool:
        # how many are in: the partner's blocks seen (carried, or going in), or any purple block seen
        # going in (over the hole or down the chute); the supply and the partner park out of view
        going_in = [b for b in self.pile if b in self.stored or sc.over_hole(self.env.body_pos(b), self.bin_xy)]
        seen = [f"pblock{i}" for i in range(self.config.total)] + going_in
        return bool(any(pixels[b].sum() > 0 for b in seen))

    def guess_hidden(self, rng: np.random.Generator) -> dict:
        return {"partner_blocks": int(rng.integers(1, self.config.total + 1)), "total": self.config.total}

    def drop_point(self) -> np.ndarray:
        """Where a carried block is let go: over the hole's centre."""
        return np.array([*self.bin_xy, RELEASE_Z])

    def make_expert(self, rng, reactive: bool = False):
        return CollabStoreExpert(self.env, rng, reactive)


class CollabStoreExpert(ScriptedExpert):
    def script(self):
        task, c = self.task, self.task.config
        yield from self.move_to(WATCH, tol=0.01)
        while not task.partner_done:  # watch the partner (idling on the left, out of its way)
            yield from self.hold(1)
        yield from self.glide(WATCH, WAIT_END, self.rng.integers(c.robot_wait[0], c.robot_wait[1] + 1))
        self.mark_decision()  # purple or green first: how many did the partner store?
        # purple blocks nearest the hole first: a rule the policy can see (a random order among identical
        # blocks makes the demonstrations multimodal; StoreNObjects' expert says what that cost)
        pile = sorted(task.pile, key=lambda b: float(np.linalg.norm(self.env.body_pos(b)[:2] - task.bin_xy)))
        for body in pile[: max(0, c.total - self.belief["partner_blocks"])] + ["green"]:
            yield from self.grasp_body(body, lift_z=PICK_Z)
            yield from self.release_at(task.drop_point(), lift_z=CARRY_Z)
        yield from self.hold(3)
