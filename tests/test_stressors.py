"""Drift stressors: reproducible per seed, each one changes what it should and nothing else."""

from __future__ import annotations

import numpy as np
import pytest

from halo_policy.envs import make_env
from halo_policy.data.rollout import run_expert
from halo_policy.envs.stressors import StressedEnv, Stressors

TASK = "RetrieveObject-v1"


def rollout(stress: str, seed: int = 3, steps: int = 60):
    env = StressedEnv(make_env(TASK, "quick", render_every=8), Stressors.parse(stress))
    obs, _ = env.reset(seed=seed)
    frames, hands = [obs["agentview"]], []
    for t in range(steps):
        obs, *_ = env.step(np.array([0.3, 0.0, 0.0, -1.0]))
        hands.append(env.hand_pos())
        if (t + 1) % 8 == 0:
            frames.append(obs["agentview"])
    env.close()
    return np.stack(frames), np.stack(hands), obs["proprio"]


def test_no_stressor_is_the_clean_env_and_stressed_runs_repeat():
    clean = rollout("")
    np.testing.assert_array_equal(rollout("")[1], clean[1])
    for stress in ("action_noise=0.3", "push_prob=0.2,push_speed=0.5", "obs_noise=0.05", "lighting=0.5"):
        a, b = rollout(stress), rollout(stress)
        for x, y in zip(a, b):
            np.testing.assert_array_equal(x, y)  # same seed, same perturbations
    moved = rollout("action_noise=0.3")[1]
    assert np.abs(moved - clean[1]).max() > 1e-3
    pushed = rollout("push_prob=0.2,push_speed=0.5")[1]
    assert np.abs(pushed - clean[1]).max() > 1e-3
    noisy = rollout("obs_noise=0.05")
    np.testing.assert_array_equal(noisy[1], clean[1])  # observation noise leaves the physics alone
    assert np.abs(noisy[0].astype(int) - clean[0].astype(int)).mean() > 3
    lit = rollout("lighting=0.5")
    np.testing.assert_array_equal(lit[1], clean[1])
    assert np.abs(lit[0][-1].astype(int) - clean[0][-1].astype(int)).mean() > 1  # the light changed


def test_the_expert_still_succeeds_under_mild_stress():
    env = StressedEnv(make_env(TASK, "quick", render_every=10**9), Stressors(action_noise=0.1, push_prob=0.01))
    wins = [run_expert(env, s)["success"] for s in range(4)]
    env.close()
    assert sum(wins) >= 3


def test_bad_stressors_are_named():
    with pytest.raises(ValueError, match="bogus"):
        Stressors.parse("bogus=1")
    with pytest.raises(ValueError, match="action_noise"):
        Stressors.parse("action_noise=-1")
    with pytest.raises(ValueError, match="not a number"):
        Stressors.parse("lighting=lots")
    assert not Stressors.parse("").active and Stressors.parse("obs_noise=0.1").active
