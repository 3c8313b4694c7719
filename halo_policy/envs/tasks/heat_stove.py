"""HeatStove: turn the stove on, heat for T minutes, turn it off; when it went on must be remembered."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from halo_policy.envs import scene as sc
from halo_policy.envs.base import Task
from halo_policy.envs.experts import CLOSED, ScriptedExpert
from halo_policy.envs.registry import register_task
from halo_policy.envs.tasks.common import check_positive, check_probability, check_ranges

OFF_RGBA, ON_RGBA = (0.18, 0.18, 0.2, 1), (0.9, 0.12, 0.05, 1)
# two buttons, one to turn the stove on and one to turn it off. With one button for both, the hand
# pressed down on it with the burner red looked the same right after the on press (go back up) and
# during the slow off press (keep pushing): the trained oracle stayed down on the button after the
# on press and held it down for the rest of the episode in 17 of 25 episodes, so it could never
# press again (docs/experiments/2026-12-24-heatstove-two-buttons.md)
OFF_BUTTON_RGBA = (0.2, 0.45, 0.95, 1)
# the on button is the start light: dull until the start delay ends, lit green then, dull again once
# the stove is on. The policy starts on a signal it sees; before it, deciding when to stop waiting was
# a guess in time that imitation could not learn (halo missed the on press in 29 of 50 episodes). A
# 6 cm lamp at the back of the table was 2 pixels in the agent view, hidden by the arm at times, and
# the trained oracle pressed 20-130 steps after it came on (the expert: 18)
ON_BUTTON_DARK, ON_BUTTON_LIT = (0.55, 0.5, 0.3, 1), (0.1, 0.9, 0.25, 1)
BURNER_RADIUS = 0.07
# mirrored per episode; the buttons 13 cm apart. Their caps are 11 cm wide: with 6 cm caps the trained
# oracle waited 3-6 cm off the off button's centre and pushed beside it; the expert now presses them
# with its aim 6 cm off in x (4 cm with 6 cm caps; docs/experiments/2026-12-24-heatstove-two-buttons.md)
BURNER_X, BURNER_Y, BUTTON_X, ON_BUTTON_Y, OFF_BUTTON_Y = 0.14, 0.06, 0.16, 0.0, -0.13
BUTTON_HALF = 0.055
PRESSED_Q, RELEASED_Q = sc.BUTTON_PRESSED_Q, -0.0065  # button joint: pressed below, released above
CUE_STEPS = 10  # the turning-on moment: 1 s from the on press, while the hand comes back up
HOVER_DZ, PUSH_DZ = 0.12, 0.085  # palm above the button cap's body: waiting, pushed fully down
OFF_PUSH_SPEED = 0.12  # of the full step: the palm goes down ~2.4 mm a step when turning the stove off
OFF_PUSH_LEAD = 10  # control steps from starting the off push to the press registering (median, measured: 7-15)
EARLY_ON_SLACK = 30  # steps from the end of the shortest start delay within which an early on press lands
TYPICAL_PRESS_STEPS = 18  # from the end of the start delay to the on press registering (median, measured)


@dataclass(frozen=True)
class HeatStoveConfig:
    durations: tuple[int, ...] = (4, 6, 8)  # T, the minutes to heat, drawn per episode
    # control steps per 'minute' (600 = real minutes at 10 Hz); at 24 the shortest heating (4 minutes)
    # outlasts the local layers' window (64 control steps), so when the stove went on is remembered
    minute_steps: int = 24
    # steps the robot wanders before the on button lights up: wide, so that guessing the on step
    # stays near chance (~0.15: a window of 25 steps in a spread of 160)
    start_delay: tuple[int, int] = (10, 170)
    # the heating may be off by this many steps: a window of 25, three query strides (8). At +-8 the
    # oracle turned the stove off a mean 5 steps early and missed the window 13 times in 35
    # (docs/experiments/2026-12-24-glide-waits.md)
    tolerance: int = 12
    max_steps: int = 460
    # training split with a spurious cue: with this probability the expert turns the stove on after
    # the shortest start delay, so the clock alone tells when to turn it off (docs/conditions.md)
    spurious: float = 0.0

    def __post_init__(self):
        check_positive(self, "minute_steps", "tolerance", "max_steps")
        check_probability(self, "spurious")
        if not self.durations or any(int(d) <= 0 for d in self.durations):
            raise ValueError(f"durations must be positive minutes, got {self.durations}")
        check_ranges(self, "start_delay")
        if 2 * self.tolerance >= self.minute_steps * min(self.durations):
            raise ValueError(f"tolerance {self.tolerance} is too wide for the shortest heating")


QUICK = HeatStoveConfig()
# paper: real minutes; the start is 10-130 s in, episodes are up to ~6200 steps
PAPER = HeatStoveConfig(minute_steps=600, start_delay=(100, 1300), tolerance=100, max_steps=7000)


@register_task("HeatStove-v1", HeatStoveConfig, {"quick": QUICK, "paper": PAPER})
class HeatStove(Task):
    """Event-time memory: turn the stove on, heat for T minutes, then turn it off on time."""

    name = "HeatStove-v1"
    memory_type = "event-time"

    def build(self, scene: sc.Scene) -> None:
        scene.add_pad("burner", (-BURNER_X, BURNER_Y, 0), BURNER_RADIUS, OFF_RGBA)  # placed per episode
        scene.add_button("on_button", (BUTTON_X, ON_BUTTON_Y, 0), ON_BUTTON_DARK, half=BUTTON_HALF)
        scene.add_button("off_button", (BUTTON_X, OFF_BUTTON_Y, 0), OFF_BUTTON_RGBA, half=BUTTON_HALF)

    def annotated_objects(self) -> list[str]:
        return ["burner", "on_button", "off_button"]

    def initialize_episode(self, rng: np.random.Generator) -> None:
        env, c = self.env, self.config
        # burner left and buttons right, or mirrored; fixed places otherwise. Placed anywhere in a
        # 12 x 16 cm area, the button was where the trained oracle failed: it started on the light
        # but pushed 3-7 cm beside the button (15 of 50 episodes never turned the stove on)
        side = 1 if rng.random() < 0.5 else -1
        # the fixed layout, not moved objects
        env.model.body_pos[env.model.body("burner").id] = (-side * BURNER_X, BURNER_Y, 0)
        env.model.body_pos[env.model.body("on_button_base").id] = (side * BUTTON_X, ON_BUTTON_Y, 0)
        env.model.body_pos[env.model.body("off_button_base").id] = (side * BUTTON_X, OFF_BUTTON_Y, 0)
        env.set_rgba("burner", OFF_RGBA)
        T = int(c.durations[int(rng.integers(len(c.durations)))])
        self.hidden = {"duration_minutes": T, "on_step": None}
        early = bool(c.spurious and rng.random() < c.spurious)  # the spurious split: the shortest delay
        self.start_step = 2 + (c.start_delay[0] if early else int(rng.integers(c.start_delay[0], c.start_delay[1] + 1)))
        if c.spurious:
            self.hidden["early_start"] = early
        self.light(False)
        self.is_on, self.off_step = False, None
        self.pushed_on_time = False  # the hand pushed down at the off button within the window
        self.is_down = {"on_button": False, "off_button": False}

    def instruction(self) -> str:
        return f"turn on the stove, heat it for {self.hidden['duration_minutes']} minutes, then turn it off"

    def light(self, lit: bool) -> None:
        """Light the on button's cap (not its housing), or make it dull again."""
        self.env.model.geom_rgba[self.env.model.geom("on_button").id] = ON_BUTTON_LIT if lit else ON_BUTTON_DARK

    def hover_pos(self, button: str) -> np.ndarray:
        """The palm's waiting place above a button's cap (its unloaded height)."""
        return self.env.body_pos(f"{button}_base") + (0, 0, sc.BUTTON_CAP_Z + HOVER_DZ)

    @property
    def heat_steps(self) -> int:
        return self.hidden["duration_minutes"] * self.config.minute_steps

    def after_step(self, step: int) -> None:
        if step == self.start_step and self.hidden["on_step"] is None:  # dark again at the on press
            self.light(True)
        if self.is_on and not self.pushed_on_time:
            self.pushed_on_time = self.pushing_on_time(step)
        if self.pressed("on_button") and not self.is_on and self.off_step is None:
            self.is_on, self.hidden["on_step"] = True, step
            self.env.set_rgba("burner", ON_RGBA)
            self.light(False)
            self.event("stove_on")
        if self.pressed("off_button") and self.is_on:
            self.is_on, self.off_step = False, step
            self.env.set_rgba("burner", OFF_RGBA)
            self.event("stove_off")
            self.failed = not self.decision_correct()  # turning it off is final

    def pressed(self, button: str) -> bool:
        """Whether `button` went down in this step (a press edge: it must come back up before it
        presses again)."""
        q = float(self.env.data.joint(f"{button}_joint").qpos[0])
        if self.is_down[button]:
            self.is_down[button] = q < RELEASED_Q
            return False
        self.is_down[button] = q < PRESSED_Q
        return self.is_down[button]

    def heated_steps(self) -> int | None:
        return None if self.off_step is None else self.off_step - self.hidden["on_step"]

    def success(self) -> bool:
        return self.off_step is not None and not self.failed

    def decision_correct(self) -> bool | None:
        d = self.heated_steps()
        return None if d is None else abs(d - self.heat_steps) <= self.config.tolerance

    memory_failure = "wrong timing: turned the stove off too early or too late"

    def oracle_features(self, step: int) -> np.ndarray:
        on = self.events_before("stove_on", step)
        if not on:
            return np.zeros(4, np.float32)
        done = (step - on[0]) / self.heat_steps  # the share of the heating done
        return np.array([1.0, done, float(done >= 1.0), float(bool(self.events_before("stove_off", step)))],
                        np.float32)

    def milestones(self) -> list[tuple[str, bool]]:
        return [("stove on (first press)", self.hidden["on_step"] is not None),
                ("stove off (second press)", self.off_step is not None)]

    def spurious_agreement(self, positions) -> bool | None:
        on = self.events_before("stove_on", 10**9)  # on within the press time of the shortest delay
        return bool(on) and on[0] <= self.config.start_delay[0] + EARLY_ON_SLACK

    def pushing_on_time(self, step: int) -> bool:
        """Whether the hand is pushing down at the off button (its palm 2 cm or more below the waiting
        height, over the cap or beside it by up to 4 cm) within the success window, counted from the
        off push's start."""
        tol, target = self.config.tolerance, self.hidden["on_step"] + self.heat_steps
        if not target - tol - OFF_PUSH_LEAD <= step <= target + tol:
            return False
        d = self.env.hand_pos() - self.hover_pos("off_button")
        return bool(d[2] < -0.02 and max(abs(d[0]), abs(d[1])) < BUTTON_HALF + 0.04)

    def memory_failure_pending(self) -> bool:
        # still on when the heating should long be over, and no push at the off button in time: a push
        # on time that did not press the button is a missed press (manipulation), not a wrong time
        on = self.hidden["on_step"]
        late = on is not None and self.env.step_count - on > self.heat_steps + self.config.tolerance
        return late and not self.pushed_on_time

    def cue_visible(self, pixels) -> bool:
        # when it went on: seen only in the moment of the on press (the burner turning red under a
        # just-pressed button); afterwards a red burner says that it is on, not since when
        on = self.hidden["on_step"]
        fresh = on is not None and self.off_step is None and self.env.step_count - on < CUE_STEPS
        return bool(fresh and (pixels["burner"].sum() + pixels["on_button"].sum()) > 0)

    def guess_hidden(self, rng: np.random.Generator) -> dict:
        # a policy without memory knows T (the instruction) and the clock, not when the stove went on
        lo, hi = self.config.start_delay
        return {"duration_minutes": self.hidden["duration_minutes"],
                "on_step": int(rng.integers(lo, hi + 1)) + TYPICAL_PRESS_STEPS}

    def make_expert(self, rng, reactive: bool = False):
        return HeatStoveExpert(self.env, rng, reactive)


class HeatStoveExpert(ScriptedExpert):
    def script(self):
        task = self.task
        yield from self.hold(2)
        yield from self.wander(task.start_step - self.env.step_count)  # until the on button lights up
        while not task.is_on:  # the on press (again, in the rare case it did not register)
            yield from self.push("on_button")
        if not self.reactive:
            self.belief = dict(task.hidden)  # perfect memory: it saw when the stove went on
        # heating: the hand waits still over the off button, so that nothing in view tells for how
        # long the stove has been on, and the off press starts from one place. (It wandered before:
        # the v1 oracle reached the button on time but from wherever it was, still moving, and pushed
        # short; 49 of 50 episodes never turned the stove off)
        yield from self.push("off_button", at=self.belief["on_step"] + task.heat_steps)
        yield from self.hold(3)

    def push(self, button: str, at: int | None = None):
        """Press `button` down with closed fingers from just above it, landing at step `at` if given
        (waiting still over it until then)."""
        hover = self.task.hover_pos(button)
        hover[:2] = self.aimed(*hover[:2])
        yield from self.set_grip(CLOSED, 1)
        yield from self.move_to(hover + (0, 0, 0.03), tol=0.01, speed=max(self.style.speed, 0.8))
        yield from self.move_to(hover, tol=0.005, jitter=False)
        if at is not None:
            yield from self.glide(hover, hover, at - OFF_PUSH_LEAD - self.env.step_count)
            self.mark_decision()
        # the off press goes down slowly (~15 steps): a policy unsure by a few steps of when to start
        # still pushes, where a 4-step push was imitated as none at all. The on press stays quick: slow,
        # it was imitated as a push that never came back up, holding the button down
        yield from self.move_to(hover - (0, 0, HOVER_DZ - PUSH_DZ), tol=0.004,
                                speed=0.5 if at is None else OFF_PUSH_SPEED, max_steps=6 if at is None else 24,
                                jitter=False)
        yield from self.move_to(hover + (0, 0, 0.04), tol=0.01, jitter=False)
