"""Run a scripted expert in a task and record everything a dataset keeps, as an `Episode`."""

from __future__ import annotations

import numpy as np

from halo_policy.data.episode import Episode
from halo_policy.envs.base import CAMERAS
from halo_policy.envs.registry import make_env

MEMORY_STRIDE = 8  # a memory entry every 8 control steps (paper, Implementation details)


def record_expert_episode(env_id: str, seed: int, preset: str = "quick", reactive: bool = False,
                          image_size: int = 64, frame_every: int = MEMORY_STRIDE, env=None,
                          corrections: float = 0.0, **overrides) -> Episode:
    """One expert demonstration. Frames and their annotations are kept every `frame_every` steps
    (step 0 included); proprioception, actions, object positions and the gripper every step.
    `corrections` > 0: every grasp and release first heads for a point up to that many metres off
    its target and then corrects (`ScriptedExpert.add_corrections`)."""
    own_env = env is None
    if own_env:
        env = make_env(env_id, preset, image_size=image_size, render_every=frame_every, **overrides)
    try:
        return _record(env, env_id, seed, preset, reactive, frame_every, corrections)
    finally:
        if own_env:
            env.close()


def _record(env, env_id, seed, preset, reactive, frame_every, corrections=0.0) -> Episode:
    obs, info = env.reset(seed=seed)
    # the expert's own randomness is derived from the seed but separate from the scene's
    expert = env.task.make_expert(np.random.default_rng([seed, 1]), reactive=reactive)
    if corrections:  # its own stream: the rest of the demonstration draws what it drew without
        expert.add_corrections(corrections, np.random.default_rng([seed, 2]))
    frames = {cam: [] for cam in CAMERAS}
    frame_steps, boxes, pixels, cue = [], [], [], []
    proprio, actions, positions, gripper = [], [], [], []

    def keep_frame(step):
        for cam in CAMERAS:
            frames[cam].append(obs[cam])
        b, p, c = env.frame_annotations()
        frame_steps.append(step)
        boxes.append(b)
        pixels.append(p)
        cue.append(c)

    step, done, decision_cue = 0, False, None
    while not done:
        if step % frame_every == 0:
            keep_frame(step)
        action = expert.act()
        if expert.decision_step == step and decision_cue is None:
            decision_cue = env.frame_annotations()[2]  # the state the decision is taken in
        proprio.append(obs["proprio"])
        positions.append(env.object_positions())
        gripper.append(env.finger_gap())
        actions.append(action)
        obs, _, terminated, truncated, info = env.step(action)
        step += 1
        # success does not end a demonstration: the expert finishes its script (lets go, backs off),
        # so the policy is taught the release as well as the approach; a failure or the time limit does
        failed = terminated and not info["success"]
        done = failed or truncated or (expert.done and step % frame_every == 0)
    task = env.task
    return Episode(
        task=env_id, preset=preset, seed=int(seed), instruction=task.instruction(),
        success=bool(task.success()), cameras=list(CAMERAS),
        frames={cam: np.stack(frames[cam]) for cam in CAMERAS},
        frame_steps=np.asarray(frame_steps, np.int32),
        proprio=np.stack(proprio).astype(np.float32), actions=np.stack(actions).astype(np.float32),
        object_names=list(env.object_names),
        object_positions=np.stack(positions).astype(np.float32),
        object_boxes=np.stack(boxes).astype(np.int16), object_pixels=np.stack(pixels).astype(np.int32),
        gripper=np.asarray(gripper, np.float32), cue_visible=np.asarray(cue, bool),
        events=[{"name": e.name, "step": int(e.step)} for e in task.events],
        hidden=dict(task.hidden),
        decision_step=int(expert.decision_step if expert.decision_step is not None else -1),
        reactive=reactive,
        meta={"decision_cue_visible": decision_cue, "decision_correct": task.decision_correct(), "failed": bool(task.failed),
              "frame_every": frame_every, "image_size": env.image_size, "belief": expert.belief}
        | ({"corrections": corrections} if corrections else {}),
    )


def run_expert(env, seed: int, reactive: bool = False, aim=(0.0, 0.0)) -> dict:
    """Roll the expert out without recording anything; for measuring success rates cheaply.
    `aim`: every grasp, release and press aimed this many metres off in (x, y) (`ScriptedExpert.aim_off`)."""
    env.reset(seed=seed)
    expert = env.task.make_expert(np.random.default_rng([seed, 1]), reactive=reactive)
    expert.aim_off(*aim)
    steps, done = 0, False
    while not done:
        _, _, terminated, truncated, _ = env.step(expert.act())
        steps += 1
        done = terminated or truncated or expert.done
    return {"success": bool(env.task.success()), "decision_correct": env.task.decision_correct(),
            "failure": env.task.failure(), "steps": steps}
