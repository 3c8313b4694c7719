"""Behaviour every memory task must show, checked for each registered task on the quick preset."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import halo_policy.envs  # noqa: F401  (registers the tasks)
from halo_policy.envs import make_env, resolve_config, task_ids
from halo_policy.data.rollout import record_expert_episode, run_expert
from halo_policy.models.policy import PolicyConfig

TASKS = task_ids()
N_SEEDS = 12  # seeds for success rates: small, deterministic, enough to tell 95% from chance
SEED0 = 1000  # disjoint from the seeds other tests use


def test_all_five_tasks_registered():
    assert sorted(TASKS) == sorted(
        ["RetrieveObject-v1", "ReturnToContainer-v1", "StoreNObjects-v1", "HeatStove-v1", "CollabStore-v1"])


def test_gym_make_with_the_module_prefix_needs_no_import_first():
    """Gymnasium's `module:id` form imports the module that registers the id: in a fresh process,
    `gym.make("halo_policy.envs:HeatStove-v1")` works with no `import halo_policy.envs` before it."""
    import subprocess
    import sys

    code = ("import gymnasium as gym; env = gym.make('halo_policy.envs:HeatStove-v1'); "
            "obs, _ = env.reset(seed=0); print(sorted(obs))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "['agentview', 'proprio', 'wrist']"


VECTOR_ENVS = """
import sys, gymnasium as gym, numpy as np

def main(context):
    env = gym.make("halo_policy.envs:RetrieveObject-v1")
    env.reset(seed=0)  # this process renders: its GL context would be inherited by a forked worker
    vec = gym.vector.AsyncVectorEnv([lambda: gym.make("halo_policy.envs:RetrieveObject-v1")] * 2, context=context)
    obs, _ = vec.reset(seed=[1, 2])
    vec.step(np.zeros((2, 4), np.float32))
    vec.close()
    print(obs["agentview"].shape)

if __name__ == "__main__":
    main(sys.argv[1])
"""


@pytest.mark.parametrize("context", ["spawn", "fork"])
def test_vector_envs_run_with_spawn_and_a_fork_after_rendering_is_a_clear_error(tmp_path, context):
    """A worker forked from a process that had rendered inherits its GL context and used to hang; now it
    says to use spawn, which works."""
    import subprocess
    import sys

    script = tmp_path / "vector.py"
    script.write_text(VECTOR_ENVS)
    out = subprocess.run([sys.executable, str(script), context], capture_output=True, text=True, timeout=300)
    if context == "spawn":
        assert out.returncode == 0 and out.stdout.strip() == "(2, 64, 64, 3)", out.stderr
    else:
        assert out.returncode != 0 and "start workers with spawn" in out.stderr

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
        # further back than the local layers' window: only retrieval reaches it
        gap = _steps_from_last_cue_to_decision(ep)
        assert gap > WINDOW_STEPS, f"seed {seed}: the cue was last seen {gap} steps before the decision"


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
    with pytest.raises(ValueError, match="RetrieveObject-v1"):
        make_env("NoSuchTask-v0")


@pytest.mark.parametrize("old", ["RetrieveObject-v0", "CollabStore-v0"])
def test_removed_v0_ids_name_their_v1_successor(old):
    new = old.replace("-v0", "-v1")
    with pytest.raises(ValueError, match=f"{old}.*removed.*{new}"):
        make_env(old)


def test_retrieve_object_k_is_configurable():
    env = make_env("RetrieveObject-v1", num_slots=3, render_every=10**9)
    outcomes = [run_expert(env, s)["success"] for s in range(3)]
    assert sum(outcomes) >= 2
    assert env.task.hidden["num_slots"] == 3



def test_red_block_is_hidden_from_the_covers_coming_down_until_its_cover_is_lifted(episodes):
    """The events that bound VQA's "hidden under a cover" phase agree with what the cameras see
    (segmentation, both cameras): no pixel of the red block between them, pixels soon after."""
    ep = episodes["RetrieveObject-v1"][0]
    step = {e["name"]: int(e["step"]) for e in ep.events}
    lowered, lifted = step["covers_lowered"], step["target_cover_lifted"]
    assert [n for n, st in step.items() if n.startswith("lifted_cover")] and all(
        st == lifted for n, st in step.items() if n.startswith("lifted_cover"))  # the expert lifts the right one
    red = ep.object_names.index("target")
    seen = ep.object_pixels[:, :, red].sum(axis=1)  # per frame, over the cameras
    # the event fires as the cover passes 3 cm, a few pixels of the block show in the frame before
    hidden = (ep.frame_steps > lowered) & (ep.frame_steps < lifted - 8)
    assert hidden.any() and seen[hidden].sum() == 0
    soon = (ep.frame_steps > lifted) & (ep.frame_steps <= lifted + 32)
    assert seen[soon].max() > 0, "the red block stays hidden after its cover was lifted"

AIMS = [(0.03, 0.0), (-0.03, 0.0), (0.0, 0.03), (0.0, -0.03), (0.03, 0.03), (-0.03, -0.03), (0.03, -0.03),
        (-0.03, 0.03)]


@pytest.mark.parametrize("task", TASKS)
def test_expert_succeeds_with_every_grasp_and_release_aimed_3cm_off(task):
    """Task suite v1 forgives the errors a policy learned from 64 px frames makes (1 cm is under a
    pixel in the agent view): every grasp, release and press aimed 3 cm off in x, in y or in both,
    without correcting, still succeeds."""
    env = make_env(task, "quick", render_every=10**9)
    failed = [(aim, seed) for aim in AIMS for seed in (SEED0, SEED0 + 1)
              if not run_expert(env, seed, aim=aim)["success"]]
    env.close()
    assert not failed, f"{task}: the expert failed with these aims and seeds: {failed}"


_FIELDS = {f.name: f.default for f in dataclasses.fields(PolicyConfig)}
WINDOW_STEPS = _FIELDS["window"] // 3 * _FIELDS["stride"]  # 24 entries, 3 per stride (2 cameras, actions): 64 steps


def _steps_from_last_cue_to_decision(ep) -> int:
    before = ep.frame_steps < ep.decision_step
    return int(ep.decision_step - ep.frame_steps[before][ep.cue_visible[before]].max())


@pytest.mark.parametrize("task", TASKS)
def test_cue_lies_further_back_than_the_local_window_on_the_paper_preset(task):
    """At the decision the last view of the cue lies further back than the local layers' window, so
    only retrieval can reach it (the quick preset is checked in test_cue_shown_then_hidden_...).
    Frames every 8 steps: the true last cue frame may be up to 7 steps later than the recorded one."""
    ep = record_expert_episode(task, SEED0, "paper", frame_every=8)
    assert ep.decision_step > 0
    assert _steps_from_last_cue_to_decision(ep) > WINDOW_STEPS + 7


@pytest.mark.parametrize("task", ["StoreNObjects-v1", "CollabStore-v1"])
def test_stored_blocks_are_hidden_from_every_camera(task, episodes):
    """A block dropped into the chute is out of every camera's view once it has slid under the table
    (segmentation counts, both cameras), for the rest of the episode: looking cannot replace counting."""
    ep = episodes[task][0]
    stored_at = {}  # object index -> first step under the table
    names = ep.object_names
    blocks = [i for i, n in enumerate(names) if n.startswith(("cube", "pblock", "rblock")) or n == "green"]
    assert any(e["name"].endswith("stored_block") for e in ep.events)
    for i in blocks:
        under = np.nonzero(ep.object_positions[:, i, 2] < -0.1)[0]
        if under.size:
            stored_at[i] = under[0]
    assert len(stored_at) >= 2, "fewer than two blocks were stored"
    for i, step in stored_at.items():
        later = ep.frame_steps > step + 1
        assert later.any() and ep.object_pixels[later][:, :, i].sum() == 0, f"{names[i]} is seen after it was stored"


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
    trained = agreement(spurious, seeds) if task != "HeatStove-v1" else None
    wins = [run_expert(spurious, s)["success"] for s in range(2000, 2004)]
    spurious.close()
    assert sum(wins) >= 3
    clean = make_env(task, "quick", render_every=10**9)
    evaluated = agreement(clean, seeds) if task != "HeatStove-v1" else None
    clean.close()
    if task == "HeatStove-v1":
        return  # its cue (when the stove went on) exists only after the expert acted: see test_collect
    assert len(trained) >= 30 and abs(np.mean(trained) - 0.9) < 0.12, np.mean(trained)
    assert np.mean(evaluated) < 0.6, np.mean(evaluated)  # chance (1/K, or 0 for StoreNObjects)


def test_return_to_container_counts_a_block_carried_low_as_picked(monkeypatch):
    """A block carried 12 mm lower than the expert carries it has still been picked up: the episode's
    phases follow it through the sink and back, and the expert still succeeds (with the block
    counted as lifted only above 7 cm, it failed these seeds)."""
    from halo_policy.envs.tasks import return_to_container as rc

    monkeypatch.setattr(rc, "CARRY_Z", rc.CARRY_Z - 0.012)
    env = make_env("ReturnToContainer-v1", render_every=10**9)
    assert all(run_expert(env, s)["success"] for s in (1, 2))
    env.close()


def test_heat_stove_on_button_is_lit_from_the_end_of_the_delay_until_the_stove_goes_on():
    from halo_policy.envs.tasks.heat_stove import ON_BUTTON_LIT

    env = make_env("HeatStove-v1", "quick", render_every=10**9)
    for seed in (0, 1):
        env.reset(seed=seed)
        task, expert = env.task, env.task.make_expert(np.random.default_rng(seed))
        light = env.model.geom("on_button").id
        lit, pushing_from = [], None
        while task.off_step is None and env.step_count < 400:
            if pushing_from is None and expert.grip > 0:  # the expert closes its fingers to push
                pushing_from = env.step_count
            env.step(expert.act())
            if np.allclose(env.model.geom_rgba[light], ON_BUTTON_LIT):
                lit.append(env.step_count)
        on = task.hidden["on_step"]
        assert lit == list(range(task.start_step, on)), (seed, task.start_step, on, lit[:3], lit[-3:])
        assert pushing_from >= task.start_step  # the expert starts on the light, not before it
    env.close()


def test_heat_stove_a_push_beside_the_off_button_on_time_is_a_missed_press_and_no_push_a_wrong_time():
    env = make_env("HeatStove-v1", "quick", render_every=10**9)
    for beside in (True, False):
        env.reset(seed=3)
        task, expert = env.task, env.task.make_expert(np.random.default_rng(3))
        done = False
        while not done and not expert.done:
            if task.is_on and beside:
                expert.aim_off(0.09, 0.0)  # the off push lands 9 cm off in x: beside the 11 cm cap
            action = expert.act() if (beside or not task.is_on) else np.array([0, 0, 0, 1], np.float32)
            _, _, terminated, truncated, _ = env.step(action)
            done = terminated or truncated
        while not done:  # run the episode out, holding still
            _, _, terminated, truncated, _ = env.step(np.array([0, 0, 0, 1], np.float32))
            done = terminated or truncated
        assert env.step_count - task.hidden["on_step"] > task.heat_steps + task.config.tolerance
        assert task.pushed_on_time == beside
        assert task.off_step is None and not task.success()
        assert task.failure()["kind"] == ("manipulation" if beside else "memory"), (beside, task.failure())
    env.close()
