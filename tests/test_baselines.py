"""Every registered policy trains in the shared loop, learns, and runs in closed loop."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch

from halo_policy.data.collect import CollectionSpec, collect
from halo_policy.data.feature_cache import build_cache
from halo_policy.envs.base import ORACLE_DIM
from halo_policy.envs.registry import make_env, replay_task
from halo_policy.eval.runner import evaluate
from halo_policy.models.policy import HaloPolicy
from halo_policy.models.registry import policy_config, policy_names
from halo_policy.models.vision import build_backbone
from halo_policy.train.dataset import load_episodes, make_batch, normalization_stats
from halo_policy.train.loop import TrainSpec, train

SPARSE = 8  # frames once a stride: these tests do not test the recipe's every-step frames, and run 8x less

TINY = {"d_model": 32, "n_local_layers": 1, "n_retrieval_layers": 1, "text_buckets": 256, "horizon": 8}
FAST = {"batch_size": 2, "queries_per_episode": 4, "warmup_epochs": 1, "val_fraction": 0.25, "augment_copies": 0}
TASK = "RetrieveObject-v1"


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    out = tmp_path_factory.mktemp("baseline_data")
    collect(CollectionSpec(TASK, "quick", episodes=3, out=out, frame_every=SPARSE), progress=False)
    return out


@pytest.fixture(scope="module")
def episodes(data):
    cache = build_cache(data, build_backbone("efficientnet_lite0", None), progress=False)
    return {kind: load_episodes(data, cache, 8, 48, oracle=True, keyframes=True, memory_input=kind)
            for kind in ("images", "objects", "text")}, cache


def test_every_paper_baseline_is_registered():
    expected = {"halo", "halo_no_vqa", "standard_transformer", "no_memory", "oracle", "window", "strided",
                "hierarchical", "gated", "smt", "transformer_xl", "lstm", "mamba", "hand_designed", "token_merging", "sam2act_pp", "remember"}
    assert expected <= set(policy_names())


@pytest.mark.parametrize("name", policy_names())
def test_policy_loss_falls_and_it_runs_in_closed_loop(name, data, episodes, tmp_path):
    by_kind, cache = episodes
    torch.manual_seed(0)
    cfg = policy_config(name, "quick", feature_dim=cache.feature_dim, n_tokens=cache.n_tokens, **TINY)
    eps = by_kind[cfg.memory_input]
    if cfg.memory_input != "images":  # training reads the vectors' size from the data
        cfg = dataclasses.replace(cfg, memory_input_dim=eps[0].memory_input.shape[2])
    model = HaloPolicy(cfg)
    model.set_normalization(**normalization_stats(eps))
    batch = make_batch(eps, np.random.default_rng(0), cfg.stride, cfg.horizon, 6)
    opt = torch.optim.AdamW(model.parameters(), lr=3e-3)
    losses = []
    for _ in range(25):  # fitting one fixed batch: every policy must be able to
        loss, _ = model(batch)
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(float(loss.detach()))
    assert losses[-1] < 0.7 * losses[0], (name, losses[0], losses[-1])

    run = tmp_path / name
    train(TrainSpec(data=data, out=run, policy=name, progress=False, train_overrides=FAST | {"epochs": 1},
                    policy_overrides=TINY))
    out = evaluate(run, episodes=1, progress=False, max_steps=24)
    assert out["policy"] == name and out["num_episodes"] == 1 and out["episodes"][0]["steps"] == 24


def test_oracle_features_of_a_stored_episode_match_the_live_env(data):
    """Training reads the oracle from the stored hidden variable and events, the closed loop from
    the env: the same numbers, at every step of an expert episode."""
    from halo_policy.data.rollout import run_expert

    for task_id in ("StoreNObjects-v1", "HeatStove-v1", "RetrieveObject-v1", "ReturnToContainer-v1"):
        env = make_env(task_id, "quick", render_every=10**9)
        run_expert(env, seed=5)
        live = [env.task.oracle_features(s) for s in range(0, env.step_count, 8)]
        events = [{"name": e.name, "step": e.step} for e in env.task.events]
        replay = replay_task(task_id, "quick", env.task.hidden, events)
        stored = [replay.oracle_features(s) for s in range(0, env.step_count, 8)]
        env.close()
        np.testing.assert_array_equal(np.stack(live), np.stack(stored))
        assert np.stack(live).shape[1] == ORACLE_DIM
        # counts and clocks move; a place does not
        assert len({tuple(x) for x in live}) > 1 or task_id in ("RetrieveObject-v1", "ReturnToContainer-v1")


def test_return_oracle_names_where_the_source_plate_stands():
    """A plate's index says neither its colour nor its place (both drawn per episode): the oracle gives
    the slot the source plate stands at, and refuses an episode that did not record it."""
    for seed in range(4):
        env = make_env("ReturnToContainer-v1", "quick", render_every=10**9)
        env.reset(seed=seed)
        task = env.task
        slot = int(np.argmax(task.oracle_features(0)))
        nearest = int(np.argmin(np.abs(task.slot_x - task.plate_xy[task.hidden["source_plate"], 0])))
        env.close()
        assert slot == nearest
    old = {k: v for k, v in task.hidden.items() if k != "source_slot"}
    with pytest.raises(ValueError, match="source_slot.*collect the demonstrations again"):
        replay_task("ReturnToContainer-v1", "quick", old, []).oracle_features(0)


def test_sentence_encoder_reproduces_all_minilm_l6_v2():
    """The plain-PyTorch MiniLM gives sentence-transformers' documented similarity for this pair."""
    from halo_policy.models.sentence import sentence_encoder

    v = sentence_encoder().encode(["A man is eating food.", "A man is eating a piece of bread.",
                                   "A man is riding a horse."])
    assert v.shape == (3, 384)
    torch.testing.assert_close(v.norm(dim=1), torch.ones(3))
    sim = v @ v.T
    assert abs(float(sim[0, 1]) - 0.7553) < 2e-3 and float(sim[0, 2]) < 0.3
