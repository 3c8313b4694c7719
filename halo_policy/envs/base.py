"""The Gymnasium environment shared by every memory task: physics, control, rendering, annotations.

An env is physics plus a `Task` object (dm_control style): the task builds its props into the scene,
randomises an episode, runs its scripted scene events, and says when it succeeded or failed. The env
owns the gripper control, the cameras and the privileged annotations.

Control runs at 10 Hz: one `step` applies a delta-xyz + gripper action, then 25 physics steps of 4 ms.
"""

from __future__ import annotations

import os
from abc import ABC, abstractmethod
from dataclasses import dataclass
from typing import Any

import gymnasium as gym
import mujoco
import numpy as np

from halo_policy.envs import scene as sc

CAMERAS = ("agentview", "wrist")
CONTROL_HZ = 10
SUBSTEPS = 25  # 25 x 4 ms = one 10 Hz control step (2 ms steps cost 1.7x and grasped no better)
MAX_DELTA = 0.02  # metres of setpoint motion per unit action per step
SETPOINT_LEAD = 0.04  # the setpoint never runs further than this ahead of the hand
PROPRIO_DIM = 8  # hand xyz, hand velocity xyz, finger gap, gripper command
ACTION_DIM = 4  # dx, dy, dz in [-1, 1] (x 2 cm), gripper in [-1 open, +1 closed]
ORACLE_DIM = 4  # the privileged hidden variable as features (Task.oracle_features), for the oracle policy


@dataclass
class Event:
    name: str
    step: int


class Task(ABC):
    """One memory task. Subclasses set `name`, `memory_type`, and implement the hooks."""

    name: str = ""
    memory_type: str = ""

    def __init__(self, config):
        self.config = config
        self.rng = np.random.default_rng(0)
        self.env: HaloEnv | None = None  # set by the env
        self.events: list[Event] = []
        self.hidden: dict[str, Any] = {}
        self.failed = False  # a final wrong decision: the episode is over and lost

    # --- building ------------------------------------------------------------------------------
    @abstractmethod
    def build(self, scene: sc.Scene) -> None:
        """Add props to the scene; called once per env."""

    def annotated_objects(self) -> list[str]:
        """Body names whose positions, boxes and visibility are annotated every frame."""
        return []

    # --- episode hooks -------------------------------------------------------------------------
    @abstractmethod
    def initialize_episode(self, rng: np.random.Generator) -> None:
        """Randomise the layout and the hidden variable; set qpos/rgba through `self.env`."""

    @abstractmethod
    def instruction(self) -> str: ...

    def before_step(self, step: int) -> None:
        """Scripted scene events (covers lowering, a partner moving) before the physics of `step`."""

    def after_step(self, step: int) -> None:
        """Detect task events after the physics of `step` (a button press, an object released)."""

    @abstractmethod
    def success(self) -> bool: ...

    @abstractmethod
    def cue_visible(self, pixels: dict[str, np.ndarray]) -> bool:
        """Whether the remembered information is visible now; `pixels[body]` = count per camera."""

    @abstractmethod
    def make_expert(self, rng: np.random.Generator, reactive: bool):
        """The scripted expert; `reactive=True` guesses the hidden variable from its prior."""

    @abstractmethod
    def guess_hidden(self, rng: np.random.Generator) -> dict[str, Any]:
        """A draw of the hidden variable from its prior: what a policy without memory can do."""

    def decision_correct(self) -> bool | None:
        """Whether the memory decision was right, or None while it has not been taken."""
        return None

    def oracle_features(self, step: int) -> np.ndarray:
        """What a perfect memory would know at control step `step`, as ORACLE_DIM numbers, from
        `hidden`, `events` (those with step <= `step`) and `config` only, so that stored episodes
        (their hidden and events) give the same features as the live env. The `oracle` policy's input."""
        raise NotImplementedError(f"{type(self).__name__} has no oracle features")

    def events_before(self, name: str, step: int) -> list[int]:
        """Steps of the events called `name` that had happened by control step `step`."""
        return [e.step for e in self.events if e.name == name and e.step <= step]

    def spurious_agreement(self, positions: dict[str, np.ndarray]) -> bool | None:
        """Whether this episode's spurious cue agrees with its hidden variable (docs/conditions.md),
        from `hidden`, `events`, `config` and the annotated objects' `positions` at step 0, so that
        stored episodes and the live env give the same answer; None where the cue is absent."""
        return None

    # --- failure taxonomy (docs/failures.md) ---------------------------------------------------
    memory_failure = "wrong remembered value"  # what a wrong decision means in this task

    def milestones(self) -> list[tuple[str, bool]]:
        """The task's ordered steps of manipulation and whether each was reached (privileged state).
        A failed episode with a right (or no) decision is a manipulation failure named after the
        first milestone it missed."""
        return []

    def memory_failure_pending(self) -> bool:
        """Whether an episode that ran out of time without a decision has already acted on a wrong
        remembered value by not acting (kept heating, stored too many). False by default."""
        return False

    def failure(self) -> dict[str, str] | None:
        """None for a success; else {"kind": "memory" | "manipulation", "detail": ...}."""
        if self.success():
            return None
        if self.decision_correct() is False or (self.decision_correct() is None and self.memory_failure_pending()):
            return {"kind": "memory", "detail": self.memory_failure}
        missed = next((name for name, reached in self.milestones() if not reached), None)
        return {"kind": "manipulation", "detail": f"missed {missed}" if missed else "timeout after the last milestone"}

    # --- helpers for subclasses ----------------------------------------------------------------
    def event(self, name: str) -> None:
        self.events.append(Event(name, self.env.step_count))


# whether this process has made a GL context for rendering, and whether its parent had when it forked
# it: a forked child inherits the parent's EGL state, and a renderer it makes then hangs
_RENDERED = {"value": False}
_RENDERED_BEFORE_FORK = {"value": False}


def _after_fork_in_child() -> None:
    _RENDERED_BEFORE_FORK["value"] = _RENDERED["value"]


os.register_at_fork(after_in_child=_after_fork_in_child)


class HaloEnv(gym.Env):
    """A tabletop memory task. Observations: RGB per camera (uint8 HxWx3) and proprioception."""

    metadata = {"render_modes": ["rgb_array"], "render_fps": CONTROL_HZ}

    def __init__(self, task: Task, image_size: int = 64, render_every: int = 1, max_steps: int = 500,
                 render_mode: str | None = "rgb_array"):
        if render_mode not in (None, "rgb_array"):
            raise ValueError(f"render_mode must be None or 'rgb_array', got {render_mode!r}")
        if image_size not in (64, 96):
            raise ValueError(f"image_size must be 64 or 96, got {image_size}")
        if render_every < 1:
            raise ValueError(f"render_every must be >= 1, got {render_every}")
        self.task = task
        task.env = self
        self.image_size = image_size
        self.render_every = render_every
        self.max_steps = max_steps
        self.render_mode = render_mode

        scene = sc.Scene(image_size=image_size)
        task.build(scene)
        self.finger_open = scene.finger_open
        self.model = mujoco.MjModel.from_xml_string(scene.to_xml())
        self.data = mujoco.MjData(self.model)
        self._renderer: mujoco.Renderer | None = None
        self._index_model()

        s = image_size
        self.observation_space = gym.spaces.Dict(
            {cam: gym.spaces.Box(0, 255, (s, s, 3), np.uint8) for cam in CAMERAS}
            | {"proprio": gym.spaces.Box(-10.0, 10.0, (PROPRIO_DIM,), np.float32)}  # metres, m/s
        )
        self.action_space = gym.spaces.Box(-1.0, 1.0, (ACTION_DIM,), np.float32)
        self.step_count = 0
        self._frames: dict[str, np.ndarray] = {}

    # --- model indices -------------------------------------------------------------------------
    def _index_model(self) -> None:
        m = self.model
        self.hand_body = m.body("hand").id
        self.hand_qadr = [m.joint(f"hand_{a}").qposadr[0] for a in "xyz"]
        self.hand_dadr = [m.joint(f"hand_{a}").dofadr[0] for a in "xyz"]
        self.hand_act = [m.actuator(f"hand_{a}").id for a in "xyz"]
        self.finger_qadr = [m.joint(f"hand_finger_{s}").qposadr[0] for s in ("left", "right")]
        self.finger_act = [m.actuator(f"hand_finger_{s}").id for s in ("left", "right")]
        self.hand_home = m.body("hand_mount").pos.copy()
        self.hand_geoms = {m.geom(f"hand_{g}").id for g in ("palm", "finger_left", "finger_right")}
        # build-time contact and gravity settings, restored at every reset (parking changes them)
        self._geom_contype = m.geom_contype.copy()
        self._geom_conaffinity = m.geom_conaffinity.copy()
        self._body_gravcomp = m.body_gravcomp.copy()
        names = self.task.annotated_objects()
        self.object_names = list(names)
        self.object_bodies = [m.body(n).id for n in names]
        # geom -> annotated-object index (-1 elsewhere), for the segmentation masks
        body_to_obj = {b: i for i, b in enumerate(self.object_bodies)}
        self._geom_obj = np.array([body_to_obj.get(int(m.geom_bodyid[g]), -1) for g in range(m.ngeom)] + [-1])

    # --- state access used by tasks and experts ------------------------------------------------
    def body_pos(self, name: str) -> np.ndarray:
        return self.data.body(name).xpos.copy()

    def hand_pos(self) -> np.ndarray:
        return self.data.xpos[self.hand_body].copy()

    def finger_gap(self) -> float:
        """Distance between the two fingers' inner faces travel (0 closed, 0.09 fully open)."""
        return float(-self.data.qpos[self.finger_qadr[0]] - self.data.qpos[self.finger_qadr[1]])

    def set_free_body(self, name: str, pos, quat=(1, 0, 0, 0)) -> None:
        j = self.model.body(name).jntadr[0]
        a = self.model.jnt_qposadr[j]
        self.data.qpos[a:a + 3] = pos
        self.data.qpos[a + 3:a + 7] = quat
        self.data.qvel[self.model.jnt_dofadr[j]:self.model.jnt_dofadr[j] + 6] = 0

    def touching_hand(self, body: str) -> bool:
        """Whether any geom of `body` is in contact with the robot's palm or fingers."""
        b = self.model.body(body).id
        for g1, g2 in self.data.contact.geom[: self.data.ncon]:
            if (g1 in self.hand_geoms and self.model.geom_bodyid[g2] == b) or \
                    (g2 in self.hand_geoms and self.model.geom_bodyid[g1] == b):
                return True
        return False

    def resting(self, body: str, max_speed: float = 0.03) -> bool:
        """Still and let go of (a block held still in the hand is not at rest)."""
        j = self.model.body(body).jntadr[0]
        dof = self.model.jnt_dofadr[j]
        speed = float(np.linalg.norm(self.data.qvel[dof:dof + 3]))
        return speed < max_speed and not self.touching_hand(body)

    def park(self, body: str, slot: int = 0) -> None:
        """Take an unused prop out of the episode: far from every camera, floating, no contacts.

        Parked props cost the physics nothing (a prop resting on the floor costs contacts every
        step); `reset` undoes parking."""
        b = self.model.body(body).id
        geoms = self.model.geom_bodyid == b
        self.model.geom_contype[geoms] = 0
        self.model.geom_conaffinity[geoms] = 0
        self.model.body_gravcomp[b] = 1.0
        self.set_free_body(body, (3.0 + 0.1 * slot, 3.0, 1.0))

    def set_rgba(self, geom_prefix: str, rgba) -> None:
        for g in range(self.model.ngeom):
            name = self.model.geom(g).name
            if name == geom_prefix or name.startswith(geom_prefix + "_"):
                self.model.geom_rgba[g] = rgba

    # --- gymnasium API -------------------------------------------------------------------------
    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        mujoco.mj_resetData(self.model, self.data)
        self.model.geom_contype[:] = self._geom_contype
        self.model.geom_conaffinity[:] = self._geom_conaffinity
        self.model.body_gravcomp[:] = self._body_gravcomp
        self.step_count = 0
        self.task.events = []
        self.task.failed = False
        self.grip_cmd = -1.0
        for q in self.finger_qadr:
            self.data.qpos[q] = -self.finger_open
        self.data.ctrl[self.finger_act] = -self.finger_open
        self.setpoint = self.hand_home.copy()
        self.task.rng = self.np_random
        self.task.initialize_episode(self.np_random)
        mujoco.mj_forward(self.model, self.data)
        # settle props onto the table before the first observation
        self._apply_setpoint()
        mujoco.mj_step(self.model, self.data, nstep=100)
        self._render_all()
        return self._observation(), self._info()

    def step(self, action):
        action = np.asarray(action, dtype=np.float64)
        if action.shape != (ACTION_DIM,):
            raise ValueError(f"action must have shape ({ACTION_DIM},), got {action.shape}")
        if not np.all(np.isfinite(action)):
            raise ValueError(f"action must be finite, got {action}")
        action = np.clip(action, -1.0, 1.0)
        self.task.before_step(self.step_count)
        hand = self.hand_pos()
        target = self.setpoint + action[:3] * MAX_DELTA
        target = np.clip(target, hand - SETPOINT_LEAD, hand + SETPOINT_LEAD)
        self.setpoint = np.clip(target, sc.WORKSPACE_LOW, sc.WORKSPACE_HIGH)
        self.grip_cmd = float(action[3])
        self._apply_setpoint()  # targets are constant within a control step
        mujoco.mj_step(self.model, self.data, nstep=SUBSTEPS)
        self.step_count += 1
        self.task.after_step(self.step_count)
        if self.step_count % self.render_every == 0:
            self._render_all()
        success = self.task.success()
        terminated = bool(success or self.task.failed)
        truncated = bool(not terminated and self.step_count >= self.max_steps)
        info = self._info()
        if terminated or truncated:  # classified at the end only: mid-episode it would be a forecast
            info["failure"] = self.task.failure()
        return self._observation(), float(success), terminated, truncated, info

    def _apply_setpoint(self) -> None:
        self.data.ctrl[self.hand_act] = self.setpoint - self.hand_home
        self.data.ctrl[self.finger_act] = -self.finger_open * (1.0 - self.grip_cmd) / 2.0

    def proprio(self) -> np.ndarray:
        vel = self.data.qvel[self.hand_dadr]
        return np.concatenate([self.hand_pos(), vel, [self.finger_gap(), self.grip_cmd]]).astype(np.float32)

    def _observation(self) -> dict[str, np.ndarray]:
        return {**{cam: self._frames[cam] for cam in CAMERAS}, "proprio": self.proprio()}

    def _info(self) -> dict[str, Any]:
        return {"instruction": self.task.instruction(), "success": self.task.success(),
                "failed": self.task.failed, "decision_correct": self.task.decision_correct()}

    def render(self):
        return np.concatenate([self._frames[c] for c in CAMERAS], axis=1)

    # --- rendering -----------------------------------------------------------------------------
    @property
    def renderer(self) -> mujoco.Renderer:
        if self._renderer is None:
            if _RENDERED_BEFORE_FORK["value"]:
                raise RuntimeError(
                    "this process was forked from one that had rendered with MuJoCo's GL context, which a "
                    "forked child cannot use (it hangs); start workers with spawn, e.g. "
                    "gym.vector.AsyncVectorEnv(fns, context='spawn') under `if __name__ == '__main__':`")
            self._renderer = mujoco.Renderer(self.model, self.image_size, self.image_size)
            _RENDERED["value"] = True
            self._scene_option = mujoco.MjvOption()
        return self._renderer

    def _update_scene(self, cam: str) -> None:
        r = self.renderer
        r.update_scene(self.data, camera=cam, scene_option=self._scene_option)
        r.scene.flags[mujoco.mjtRndFlag.mjRND_SHADOW] = 0
        r.scene.flags[mujoco.mjtRndFlag.mjRND_REFLECTION] = 0

    def _render_all(self) -> None:
        for cam in CAMERAS:
            self._update_scene(cam)
            self._frames[cam] = self.renderer.render().copy()

    def segmentation(self) -> np.ndarray:
        """Annotated-object index per pixel for each camera, (C, H, W) int, -1 for anything else."""
        r = self.renderer
        r.enable_segmentation_rendering()
        try:
            masks = []
            for cam in CAMERAS:
                self._update_scene(cam)
                seg = r.render()
                geom = np.where(seg[..., 1] == int(mujoco.mjtObj.mjOBJ_GEOM), seg[..., 0], -1)
                masks.append(self._geom_obj[geom])
        finally:
            r.disable_segmentation_rendering()
        return np.stack(masks)

    def frame_annotations(self) -> tuple[np.ndarray, np.ndarray, bool]:
        """(boxes (C, O, 4), pixel counts (C, O), cue visible) for the current state."""
        seg = self.segmentation()
        C, O = len(CAMERAS), len(self.object_names)
        boxes = np.full((C, O, 4), -1, np.int16)
        pixels = np.zeros((C, O), np.int32)
        for c in range(C):
            for o in range(O):
                ys, xs = np.nonzero(seg[c] == o)
                pixels[c, o] = xs.size
                if xs.size:
                    boxes[c, o] = (xs.min(), ys.min(), xs.max() + 1, ys.max() + 1)
        counts = {n: pixels[:, i] for i, n in enumerate(self.object_names)}
        return boxes, pixels, bool(self.task.cue_visible(counts))

    def object_positions(self) -> np.ndarray:
        return self.data.xpos[self.object_bodies].astype(np.float32).reshape(len(self.object_bodies), 3)

    def close(self):
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None
