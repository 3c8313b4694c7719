"""HaloPolicy.from_pretrained / select_action in a foreign control loop: Gymnasium's Reacher-v5 (MuJoCo).

Demonstrations are Reacher rollouts (a proportional controller toward the target plus noise) written as a
robomimic-style file, imported, trained for two steps; then the deployed policy drives a fresh Reacher
with only the deploy config changed (camera and state keys, dimensions, image size).
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import gymnasium as gym
import h5py
import numpy as np
import pytest

from halo_policy.data.importers import ImportSpec, run_import
from halo_policy.deploy import DeployConfig, HaloPolicy

TINY = {"d_model": 32, "n_local_layers": 1, "n_retrieval_layers": 1, "text_buckets": 256, "horizon": 8}
TWO_STEPS = {"epochs": 1, "batch_size": 1, "queries_per_episode": 4, "warmup_epochs": 1, "val_fraction": 0.34,
             "augment_copies": 0}
REACHER = dict(render_mode="rgb_array", width=64, height=64)


def reacher_rollouts(path, episodes=3, steps=24):
    env = gym.make("Reacher-v5", **REACHER)
    rng = np.random.default_rng(0)
    with h5py.File(path, "w") as f:
        data = f.create_group("data")
        for i in range(episodes):
            obs, _ = env.reset(seed=i)
            states, images, actions = [], [], []
            for _ in range(steps):
                states.append(obs)
                images.append(env.render())
                a = np.clip(5.0 * obs[8:10] + rng.normal(0, 0.2, 2), -1, 1).astype(np.float32)
                actions.append(a)
                obs, *_ = env.step(a)
            g = data.create_group(f"demo_{i}")
            g["actions"] = np.stack(actions)
            g["obs/rgb_image"] = np.stack(images)
            g["obs/state"] = np.stack(states)
    env.close()
    return path


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory):
    from halo_policy.train.loop import TrainSpec, train

    root = tmp_path_factory.mktemp("reacher")
    src = reacher_rollouts(root / "reacher.hdf5")
    run_import(ImportSpec("robomimic", src, root / "data", cameras={"front": "rgb_image"},
                          state_keys=["state"], instruction="reach the red target", fps=50, progress=False))
    result = train(TrainSpec(data=root / "data", out=root / "run", progress=False, train_overrides=TWO_STEPS,
                             policy_overrides=TINY | {"proprio_dim": 10, "action_dim": 2}))
    assert result["steps"] == 2
    return root / "run"


CONFIG = DeployConfig(cameras={"front": "pixels"}, proprio_key="state", proprio_dim=10,
                      action_dim=2, image_size=64)


def drive(policy, steps=20, seed=123, size=64):
    env = gym.make("Reacher-v5", render_mode="rgb_array", width=size, height=size)
    obs, _ = env.reset(seed=seed)
    policy.reset()
    actions = []
    for _ in range(steps):
        action = policy.select_action({"pixels": env.render(), "state": obs})
        actions.append(action)
        obs, _, terminated, truncated, _ = env.step(action)
        assert not (terminated or truncated)
    env.close()
    return np.stack(actions)


def test_select_action_drives_a_foreign_env(run_dir):
    policy = HaloPolicy.from_pretrained(run_dir, CONFIG)
    assert policy.fps == 50.0 and policy.instruction == "reach the red target" and policy.stride == 8
    actions = drive(policy)
    assert actions.shape == (20, 2) and actions.dtype == np.float32 and np.all(np.abs(actions) <= 1)
    assert len(policy.latencies_ms) == math.ceil(20 / policy.stride)  # one query per stride, queue in between
    assert policy.agent.policy.state is not None  # the memory holds the earlier strides
    policy.latencies_ms.clear()
    again = drive(policy)  # reset() clears memory and queue: the same episode gives the same actions
    np.testing.assert_array_equal(actions, again)
    assert len(policy.latencies_ms) == 3


def test_a_run_copied_without_its_dataset_keeps_its_rate_and_instruction(run_dir, tmp_path):
    import shutil

    copy = tmp_path / "elsewhere" / "run"
    shutil.copytree(run_dir, copy)
    data = json.loads((copy / "config.json").read_text())["data"]
    data_dir = Path(data["dir"])
    hidden = data_dir.with_name("data-moved")
    data_dir.rename(hidden)  # the training dataset is gone from where the run says it was
    try:
        policy = HaloPolicy.from_pretrained(copy, CONFIG)
        assert policy.fps == 50.0 and policy.instruction == "reach the red target"
    finally:
        hidden.rename(data_dir)


def test_deploy_equals_the_closed_loop_agent(run_dir):
    """select_action is ClosedLoopAgent.query with the keys mapped: same actions as driving the agent directly."""
    from halo_policy.eval.runner import ClosedLoopAgent

    policy = HaloPolicy.from_pretrained(run_dir, CONFIG)
    env = gym.make("Reacher-v5", **REACHER)
    obs, _ = env.reset(seed=7)
    policy.reset()
    agent = ClosedLoopAgent(policy.agent.policy, policy.agent.backbone, cameras=["front"])
    mine, ref, since = [], [], None
    for _ in range(2):
        o = {"pixels": env.render(), "state": obs}
        chunk = [policy.select_action(o) for _ in range(policy.stride)]
        mine += chunk
        for a in chunk:
            obs, *_ = env.step(a)
    env.reset(seed=7)
    policy.agent.policy.reset()
    obs, _ = env.reset(seed=7)
    for _ in range(2):
        img = env.render()
        chunk, _, _ = agent.query({"front": img, "proprio": obs.astype(np.float32)},
                                  "reach the red target", since)
        since = chunk
        ref += list(chunk)
        for a in chunk:
            obs, *_ = env.step(a)
    env.close()
    np.testing.assert_allclose(np.stack(mine), np.stack(ref), atol=1e-6)


def test_replanning_deploy_equals_the_closed_loop_episode(run_dir):
    """replan=4: a query every 4 calls; the stride's queries get the 8 actions returned since, the
    ones in between read the memory at offset 4, exactly as `run_episode` drives the agent."""
    from halo_policy.eval.runner import ClosedLoopAgent

    policy = HaloPolicy.from_pretrained(run_dir, CONFIG, replan=4)
    assert policy.agent.replan == 4 and "replan=4" in repr(policy)
    mine = drive(policy, steps=20, seed=9)
    assert len(policy.latencies_ms) == 5
    agent = ClosedLoopAgent(policy.agent.policy, policy.agent.backbone, replan=4, cameras=["front"])
    agent.policy.reset()
    env = gym.make("Reacher-v5", **REACHER)
    obs, _ = env.reset(seed=9)
    ref: list[np.ndarray] = []
    while len(ref) < 20:
        img, offset = env.render(), len(ref) % policy.stride
        since = np.stack(ref[-policy.stride:]) if ref and offset == 0 else None
        chunk, _, _ = agent.query({"front": img, "proprio": obs.astype(np.float32)},
                                  "reach the red target", since, offset)
        for a in chunk:
            ref.append(a)
            obs, *_ = env.step(a)
    env.close()
    np.testing.assert_allclose(mine, np.stack(ref)[:20], atol=1e-6)
    with pytest.raises(ValueError, match="replan must divide the memory stride 8"):
        HaloPolicy.from_pretrained(run_dir, CONFIG, replan=3)


def test_other_image_sizes_and_clear_errors(run_dir):
    policy = HaloPolicy.from_pretrained(run_dir, CONFIG)
    assert drive(policy, steps=9, size=96).shape == (9, 2)  # 96 px renders are resized to the run's 64
    chw = np.zeros((3, 64, 64), np.float32)  # LeRobot-style CHW floats work too
    policy.reset()
    assert policy.select_action({"pixels": chw, "state": np.zeros(10)}).shape == (2,)
    with pytest.raises(ValueError, match="action_dim is 6 but the run"):
        HaloPolicy.from_pretrained(run_dir, CONFIG, action_dim=6)
    policy.reset()
    with pytest.raises(KeyError, match="'pixels'"):
        policy.select_action({"rgb": chw, "state": np.zeros(10)})
    with pytest.raises(ValueError, match="has 4 values, the run was trained on 10"):
        policy.select_action({"pixels": chw, "state": np.zeros(4)})
    assert policy.agent.policy.config.num_cameras == 1 and policy.cameras == {"front": "pixels"}
    with pytest.raises(ValueError, match="must map the run's cameras \\['front'\\].*missing \\['front'\\]"):
        HaloPolicy.from_pretrained(run_dir, CONFIG, cameras={"agentview": "pixels"})
