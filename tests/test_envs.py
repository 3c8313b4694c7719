"""Behaviour every memory task must show, checked for each registered task on the quick preset."""

from __future__ import annotations

import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import halo_policy.envs  # noqa: F401  (registers the tasks)
from halo_policy.envs import make_env, resolve_config, task_ids
from halo_policy.envs.rollout import record_expert_episode, run_expert

TASKS = task_ids()
N_SEEDS = 12  # seeds for success rates: small, deterministic, enough to tell 95% from chance
SEED0 = 1000  # disjoint from the seeds other tests use


def test_all_five_tasks_registered():
    assert sorted(TASKS) == sorted(
        ["RetrieveObject-v0", "ReturnToContainer-v0", "StoreNObjects-v0", "HeatStove-v0", "CollabStore-v0"])


@pytest.fixture(scope="module")
def episodes():
    """Two recorded expert episodes per task on the same seed, shared by the checks below."""
    return {t: (record_expert_episode(t, SEED0), record_expert_episode(t, SEED0)) for t in TASKS}


@pytest.mark.parametrize("task", TASKS)
def test_gymnasium_env_checker(task):
    import gymnasium as gym

    env = gym.make(task)
    check_env(env.unwrapped, skip_render_check=False)
    env.close()


@pytest.mark.parametrize("task", TASKS)
def test_same_seed_same_episode(task, episodes):
    a, b = episodes[task]
    np.testing.assert_array_equal(a.actions, b.actions)
    np.testing.assert_array_equal(a.proprio, b.proprio)
    for cam in a.cameras:
        np.testing.assert_array_equal(a.frames[cam], b.frames[cam])
    assert a.events == b.events and a.hidden == b.hidden
    c = record_expert_episode(task, SEED0 + 1)
    assert c.num_steps != a.num_steps or not np.array_equal(c.actions, a.actions[: c.num_steps])


@pytest.mark.parametrize("task", TASKS)
def test_frames_are_not_blank_and_cameras_differ(task, episodes):
    ep = episodes[task][0]
    front, wrist = ep.frames["agentview"], ep.frames["wrist"]
    assert front.shape == wrist.shape and front.shape[1:] == (64, 64, 3)
    for frames in (front, wrist):
        assert frames.std(axis=(1, 2, 3)).min() > 5.0, "a frame is (nearly) uniform"
    assert np.abs(front.astype(int) - wrist.astype(int)).mean() > 10.0
    ep.validate()


@pytest.mark.parametrize("task", TASKS)
def test_cue_shown_then_hidden_at_the_decision(task):
    for seed in range(SEED0, SEED0 + 4):
        ep = record_expert_episode(task, seed)
        assert ep.decision_step > 0, "the expert never took its memory decision"
        assert ep.meta["decision_cue_visible"] is False, f"seed {seed}: cue visible at the decision step"
        before = ep.frame_steps < ep.decision_step
        assert ep.cue_visible[before].any(), f"seed {seed}: the cue was never shown before the decision"


@pytest.mark.parametrize("task", TASKS)
def test_expert_succeeds_and_guessing_does_not(task):
    env = make_env(task, "quick", render_every=10**9)  # no rendering: success rates only
    expert = [run_expert(env, s)["success"] for s in range(SEED0, SEED0 + N_SEEDS)]
    guess = [run_expert(env, s, reactive=True) for s in range(SEED0, SEED0 + N_SEEDS)]
    env.close()
    expert_rate = np.mean(expert)
    guess_rate = np.mean([g["success"] for g in guess])
    print(f"{task}: expert {expert_rate:.2f}, guessing {guess_rate:.2f}")
    assert expert_rate >= 11 / 12
    assert guess_rate <= 0.75 and guess_rate <= expert_rate - 0.25
    # a wrong guess must be wrong on the decision, not a manipulation accident
    decided = [g["decision_correct"] for g in guess if g["decision_correct"] is not None]
    assert decided and np.mean(decided) < 0.8
    # the failure taxonomy: a wrong guess is a memory failure, a success has none
    for g in guess:
        if g["decision_correct"] is False:
            assert g["failure"]["kind"] == "memory", g
    assert all(g["failure"] is None for g in guess if g["success"])


@pytest.mark.parametrize("task", TASKS)
def test_a_robot_that_never_moves_fails_on_manipulation_at_the_first_milestone(task):
    env = make_env(task, "quick", render_every=10**9)
    env.reset(seed=SEED0)
    done, info = False, {}
    while not done:
        _, _, terminated, truncated, info = env.step(np.array([0.0, 0.0, 0.0, -1.0]))
        done = terminated or truncated
    milestones = env.task.milestones()
    env.close()
    assert milestones and not any(reached for _, reached in milestones)
    assert info["failure"] == {"kind": "manipulation", "detail": f"missed {milestones[0][0]}"}


@pytest.mark.parametrize("task", TASKS)
def test_bad_options_name_the_field(task):
    with pytest.raises(ValueError, match="max_steps"):
        resolve_config(task, "quick", max_steps=0)
    with pytest.raises(ValueError, match="no_such_option"):
        resolve_config(task, "quick", no_such_option=1)
    with pytest.raises(ValueError, match="preset"):
        resolve_config(task, "huge")


def test_unknown_task_lists_known_ones():
    with pytest.raises(ValueError, match="RetrieveObject-v0"):
        make_env("NoSuchTask-v0")


def test_retrieve_object_k_is_configurable():
    env = make_env("RetrieveObject-v0", num_slots=3, render_every=10**9)
    outcomes = [run_expert(env, s)["success"] for s in range(3)]
    assert sum(outcomes) >= 2
    assert env.task.hidden["num_slots"] == 3


def test_return_to_container_fingers_grasp_a_block_2_5cm_off(monkeypatch):
    """ReturnToContainer widens its fingers: the expert still succeeds with every grasp aimed 2.5 cm
    off the block, in x (the closing axis) or in y; with the shared fingers the x offset fails."""
    from halo_policy.envs import scene as sc
    from halo_policy.envs.experts import ScriptedExpert
    from halo_policy.envs.tasks import return_to_container as rc

    grasp = ScriptedExpert.grasp
    offset = np.zeros(3)
    monkeypatch.setattr(ScriptedExpert, "grasp", lambda self, pos, lift_z=0.2: grasp(self, pos + offset, lift_z))

    def outcomes(dx, dy, seeds=(0, 1)):
        offset[:] = (dx, dy, 0)
        env = make_env("ReturnToContainer-v0", render_every=10**9)
        out = [run_expert(env, s)["success"] for s in seeds]
        env.close()
        return out

    assert all(outcomes(0.025, 0) + outcomes(0, 0.025))
    monkeypatch.setattr(rc, "FINGER_OPEN", sc.FINGER_OPEN)
    monkeypatch.setattr(rc, "FINGER_HALF_WIDTH", sc.FINGER_HALF_WIDTH)
    assert not any(outcomes(0.025, 0))
    other = make_env("StoreNObjects-v0", render_every=10**9)
    assert other.finger_open == sc.FINGER_OPEN  # the other tasks keep the shared fingers
    other.close()


@pytest.mark.parametrize("task", TASKS)
def test_demonstration_runs_past_success_to_the_end_of_the_script(task, episodes):
    ep = episodes[task][0]
    env = make_env(task, "quick")
    env.reset(seed=SEED0)
    first_success = None
    for i, action in enumerate(ep.actions):
        _, _, terminated, _, info = env.step(action)
        if info["success"] and first_success is None:
            first_success = i
    env.close()
    assert ep.success and first_success is not None
    # the expert's release and retreat after the first successful step are recorded too
    assert first_success < len(ep.actions) - 3, (first_success, len(ep.actions))


@pytest.mark.parametrize("task", TASKS)
def test_spurious_split_agrees_in_training_and_not_in_evaluation(task):
    """With --spurious P the cue agrees with the hidden variable in about P of the episodes; the
    evaluation config (no spurious option) draws it independently; the expert still succeeds."""
    from halo_policy.envs.stressors import Stressors  # noqa: F401  (imported with the envs)

    def agreement(env, seeds):
        out = []
        for s in seeds:
            env.reset(seed=s)
            positions = {n: env.body_pos(n) for n in env.task.annotated_objects()}
            out.append(env.task.spurious_agreement(positions))
        return [a for a in out if a is not None]

    seeds = range(2000, 2040)
    spurious = make_env(task, "quick", render_every=10**9, spurious=0.9)
    trained = agreement(spurious, seeds) if task != "HeatStove-v0" else None
    wins = [run_expert(spurious, s)["success"] for s in range(2000, 2004)]
    spurious.close()
    assert sum(wins) >= 3
    clean = make_env(task, "quick", render_every=10**9)
    evaluated = agreement(clean, seeds) if task != "HeatStove-v0" else None
    clean.close()
    if task == "HeatStove-v0":
        return  # its cue (when the stove went on) exists only after the expert acted: see test_collect
    assert len(trained) >= 30 and abs(np.mean(trained) - 0.9) < 0.12, np.mean(trained)
    assert np.mean(evaluated) < 0.6, np.mean(evaluated)  # chance (1/K, or 0 for StoreNObjects)


def test_return_to_container_counts_a_block_carried_low_as_picked(monkeypatch):
    """A block carried 12 mm lower than the expert carries it has still been picked up: the episode's
    phases follow it through the sink and back, and the expert still succeeds (with the block
    counted as lifted only above 7 cm, it failed these seeds)."""
    from halo_policy.envs.tasks import return_to_container as rc

    monkeypatch.setattr(rc, "CARRY_Z", rc.CARRY_Z - 0.012)
    env = make_env("ReturnToContainer-v0", render_every=10**9)
    assert all(run_expert(env, s)["success"] for s in (1, 2))
    env.close()
