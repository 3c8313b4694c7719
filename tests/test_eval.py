"""Closed-loop evaluation: Wilson intervals, summaries, and real short episodes in RetrieveObject."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
import torch
from torch import nn

from halo_policy.eval import runner
from halo_policy.eval.metrics import format_summary, summarize, wilson_interval
from halo_policy.eval.runner import ClosedLoopAgent, EvalSpec, evaluate, make_eval_env, run_episode
from halo_policy.models import batch_keys as K
from halo_policy.models.policy import HaloPolicy, PolicyConfig
from halo_policy.train.checkpoint import BEST, LAST, write_config, save_weights

TASK = "RetrieveObject-v1"
MAX_STEPS = 20  # 3 queries: steps 0, 8, 16
STRIDE = 8


# --- metrics -----------------------------------------------------------------------------------
@pytest.mark.parametrize("k, n, expected", [
    (8, 10, (0.490, 0.943)),
    (0, 10, (0.000, 0.278)),
    (10, 10, (0.722, 1.000)),
    (25, 50, (0.366, 0.634)),
    (1, 1, (0.207, 1.000)),
])
def test_wilson_interval_known_values(k, n, expected):
    lo, hi = wilson_interval(k, n)
    assert lo == pytest.approx(expected[0], abs=5e-4) and hi == pytest.approx(expected[1], abs=5e-4)


def test_wilson_interval_edge_cases():
    assert wilson_interval(0, 0) == (0.0, 1.0)
    lo90, hi90 = wilson_interval(8, 10, z=1.645)
    lo95, hi95 = wilson_interval(8, 10)
    assert lo95 < lo90 < 0.8 < hi90 < hi95
    for bad in ((11, 10), (-1, 10), (0, -1)):
        with pytest.raises(ValueError):
            wilson_interval(*bad)


def test_summarize_and_format():
    results = [
        {"seed": 10, "success": True, "decision_correct": True, "steps": 100, "wall_s": 1.0, "latencies_ms": [1.0, 3.0]},
        {"seed": 11, "success": False, "decision_correct": False, "steps": 200, "wall_s": 2.0, "latencies_ms": [2.0]},
        {"seed": 12, "success": False, "decision_correct": None, "steps": 300, "wall_s": 3.0, "latencies_ms": [6.0]},
        {"seed": 13, "success": False, "decision_correct": True, "steps": 400, "wall_s": 4.0, "latencies_ms": [4.0]},
    ]
    s = summarize(results, wall_s=5.5)
    assert s["num_episodes"] == 4 and s["successes"] == 1 and s["success_rate"] == 0.25
    assert s["ci95"] == pytest.approx(list(wilson_interval(1, 4)))
    assert s["decisions"] == 3 and s["decision_accuracy"] == pytest.approx(2 / 3)
    assert s["mean_latency_ms"] == pytest.approx(3.2) and s["queries"] == 5
    assert s["p95_latency_ms"] == pytest.approx(float(np.percentile([1, 3, 2, 6, 4], 95)))
    assert s["mean_episode_steps"] == 250 and s["wall_s"] == 5.5 and s["episode_wall_s"] == 10.0
    assert s["outcomes"] == "Sx.f"
    text = format_summary(s | {"task": TASK, "episodes": results})
    assert TASK in text and "0.250" in text and "Sx.f" in text and "failed seeds: 11, 12, 13" in text
    assert "seed 10" in text
    assert summarize([])["success_rate"] is None  # nothing to summarise does not crash
    format_summary(summarize([]))


def test_failure_shares_and_details():
    base = {"decision_correct": None, "steps": 1, "wall_s": 0.0, "latencies_ms": []}
    results = [base | {"seed": 0, "success": True, "failure": None},
               base | {"seed": 1, "success": False, "failure": {"kind": "memory", "detail": "wrong location"}},
               base | {"seed": 2, "success": False, "failure": {"kind": "manipulation", "detail": "missed grasp"}},
               base | {"seed": 3, "success": False, "failure": {"kind": "manipulation", "detail": "missed grasp"}},
               base | {"seed": 4, "success": False}]  # an older result without the field
    s = summarize(results)
    assert s["memory_failure_rate"] == 0.2 and s["manipulation_failure_rate"] == 0.4
    assert s["failure_counts"] == {"memory": 1, "manipulation": 2, "unclassified": 1}
    assert list(s["failure_details"].items()) == [("manipulation: missed grasp", 2), ("memory: wrong location", 1)]
    text = format_summary(s)
    assert "memory 0.20, manipulation 0.40" in text and "2 x manipulation: missed grasp" in text


# --- a tiny run directory ------------------------------------------------------------------------
class StandInBackbone(nn.Module):
    """Same `encode` contract as vision.FrozenBackbone: uint8 (N, H, W, 3) -> (N, 4, feature_dim)."""

    def __init__(self, feature_dim: int = 16):
        super().__init__()
        g = torch.Generator().manual_seed(0)
        self.proj = nn.Linear(3, feature_dim)
        with torch.no_grad():
            self.proj.weight.copy_(torch.randn(feature_dim, 3, generator=g))
            self.proj.bias.zero_()

    @torch.no_grad()
    def encode(self, images):
        x = torch.as_tensor(np.asarray(images)).float() / 255.0  # (N, H, W, 3)
        N, H, W, _ = x.shape
        quads = x.reshape(N, 2, H // 2, 2, W // 2, 3).mean(dim=(2, 4)).reshape(N, 4, 3)
        return self.proj(quads)


def _real_backbone():
    try:
        from halo_policy.models.vision import build_backbone

        return build_backbone("efficientnet_lite0", None)
    except Exception as e:  # not written yet, or its packages missing
        pytest.skip(f"the real efficientnet_lite0 backbone is not available: {type(e).__name__}: {e}")


def _tiny_policy(feature_dim: int, n_tokens: int, seed: int = 0) -> HaloPolicy:
    torch.manual_seed(seed)
    cfg = PolicyConfig(d_model=32, n_heads=2, n_local_layers=1, n_retrieval_layers=1, window=6, k=2, horizon=16,
                       stride=STRIDE, feature_dim=feature_dim, n_tokens=n_tokens, dropout=0.0, text_buckets=64)
    return HaloPolicy(cfg).eval()


def make_run(path, feature_dim, n_tokens, backbone="efficientnet_lite0", train_seeds=(0, 100)):
    policy = _tiny_policy(feature_dim, n_tokens)
    write_config(path, {"policy": policy.config.to_dict(), "train": {},
                        "data": {"task": TASK, "preset": "quick", "image_size": 64,
                                 "backbone": {"name": backbone, "weights": None},
                                 "train_seeds": list(train_seeds), "frame_every": STRIDE}})
    save_weights(path / BEST, policy)
    save_weights(path / LAST, policy)
    return path


@pytest.fixture(scope="module")
def real_run(tmp_path_factory):
    bb = _real_backbone()
    n_tokens, feature_dim = bb.encode(np.zeros((1, 64, 64, 3), np.uint8)).shape[1:]
    return make_run(tmp_path_factory.mktemp("run"), int(feature_dim), int(n_tokens))


@pytest.fixture()
def stand_in_run(tmp_path, monkeypatch):
    """A run whose backbone is the stand-in (in-process evaluation only)."""
    monkeypatch.setattr(runner, "load_backbone", lambda name, weights: StandInBackbone(16))
    return make_run(tmp_path / "run", 16, 4, backbone="stand-in")


# --- closed loop -------------------------------------------------------------------------------
EPISODE_FIELDS = {"seed", "success", "decision_correct", "failed", "steps", "queries", "wall_s", "latencies_ms",
                  "encode_ms", "infer_ms", "action_digest", "closes"}


@pytest.fixture(scope="module")
def real_result(real_run):
    return evaluate(real_run, episodes=2, progress=False, max_steps=MAX_STEPS)


def test_closed_loop_with_real_backbone(real_result):
    out = real_result
    assert out["task"] == TASK and out["num_episodes"] == 2 and out["seeds"] == [1_000_000, 1_000_002]
    assert out["workers"] == 1 and out["stride"] == STRIDE and out["max_steps"] == MAX_STEPS
    assert 0 <= out["success_rate"] <= 1 and 0 <= out["ci95"][0] <= out["ci95"][1] <= 1
    assert out["mean_latency_ms"] > 0 and out["p95_latency_ms"] > 0
    for i, ep in enumerate(out["episodes"]):
        assert EPISODE_FIELDS <= set(ep)
        assert ep["seed"] == 1_000_000 + i
        assert 1 <= ep["steps"] <= MAX_STEPS
        assert ep["queries"] == math.ceil(ep["steps"] / STRIDE) == len(ep["latencies_ms"])
        assert ep["decision_correct"] in (None, True, False)
        assert (ep["failure"] is None) == ep["success"]
        assert ep["failure"] is None or ep["failure"]["kind"] in ("memory", "manipulation")
    assert out["episodes"][0]["action_digest"] != out["episodes"][1]["action_digest"]  # seeds differ
    assert "success rate" in format_summary(out)


def test_deterministic_across_worker_processes(real_run, real_result):
    """Same seeds again, now in two spawned workers: the same actions and outcomes."""
    again = evaluate(real_run, episodes=2, workers=2, progress=False, max_steps=MAX_STEPS)
    assert again["workers"] == 2
    for a, b in zip(real_result["episodes"], again["episodes"]):
        assert (a["seed"], a["action_digest"], a["success"], a["steps"]) == \
               (b["seed"], b["action_digest"], b["success"], b["steps"])


def test_queries_every_stride_and_actions_since():
    """The policy is queried at steps 0, 8, 16, ...; each query after the first receives exactly
    the stride of actions executed since, and the executed actions are the clipped chunk."""
    policy = _tiny_policy(16, 4)
    with torch.no_grad():  # big outputs so clipping matters
        policy.action_std.fill_(5.0)
    calls = []
    original = policy.predict_action_chunk

    def counting(obs, offset=0):
        assert offset == 0
        chunk = original(obs, offset=offset)
        since = obs[K.ACTIONS_SINCE]
        calls.append((None if since is None else since[0].clone().numpy(), chunk[0].clone().numpy()))
        return chunk

    policy.predict_action_chunk = counting
    spec = EvalSpec(run_dir="-", task=TASK, preset="quick", image_size=64, backbone="stand-in",
                    backbone_weights=None, max_steps=MAX_STEPS)
    agent = ClosedLoopAgent(policy, StandInBackbone(16))
    env = make_eval_env(spec, STRIDE)
    try:
        assert env.render_every == STRIDE
        res = run_episode(agent, env, seed=1_000_123, keep_actions=True, record_frames=True)
    finally:
        env.close()
    steps, actions = res["steps"], res["actions"]
    assert len(calls) == res["queries"] == math.ceil(steps / STRIDE)
    assert actions.shape == (steps, 4) and np.abs(actions).max() <= 1.0
    assert np.abs(np.stack([c for _, c in calls])).max() > 1.0  # the raw chunks did need clipping
    assert calls[0][0] is None
    for q, (since, chunk) in enumerate(calls):
        n = min(STRIDE, steps - q * STRIDE)
        np.testing.assert_array_equal(actions[q * STRIDE:q * STRIDE + n], np.clip(chunk[:n], -1, 1))
        if q:
            np.testing.assert_array_equal(since, actions[(q - 1) * STRIDE:q * STRIDE])
    assert res["frames"]["agentview"].shape == (res["queries"], 64, 64, 3)


def test_replanning_queries_between_strides():
    """replan=2: a query every 2 steps, offsets 0, 2, 4, 6 within each stride; only the stride
    queries receive the stride's executed actions, and 2 actions of each chunk are executed."""
    policy = _tiny_policy(16, 4)
    calls = []
    original = policy.predict_action_chunk

    def recording(obs, offset=0):
        chunk = original(obs, offset=offset)
        since = obs[K.ACTIONS_SINCE]
        calls.append((offset, None if since is None else since[0].clone().numpy(), chunk[0].clone().numpy()))
        return chunk

    policy.predict_action_chunk = recording
    spec = EvalSpec(run_dir="-", task=TASK, preset="quick", image_size=64, backbone="stand-in",
                    backbone_weights=None, max_steps=MAX_STEPS, replan=2)
    agent = ClosedLoopAgent(policy, StandInBackbone(16), replan=spec.replan)
    env = make_eval_env(spec, agent.replan)
    try:
        assert env.render_every == 2
        res = run_episode(agent, env, seed=1_000_123, keep_actions=True)
    finally:
        env.close()
    steps, actions = res["steps"], res["actions"]
    assert len(calls) == res["queries"] == math.ceil(steps / 2)
    for q, (offset, since, chunk) in enumerate(calls):
        assert offset == (2 * q) % STRIDE
        n = min(2, steps - 2 * q)
        np.testing.assert_array_equal(actions[2 * q:2 * q + n], np.clip(chunk[:n], -1, 1))
        if offset or q == 0:
            assert since is None
        else:
            np.testing.assert_array_equal(since, actions[2 * q - STRIDE:2 * q])
    for bad in (0, 3, 16):
        with pytest.raises(ValueError, match="replan must divide the memory stride 8"):
            ClosedLoopAgent(policy, StandInBackbone(16), replan=bad)


def test_chunk_ensembling_blends_the_overlapping_predictions():
    """horizon 16 = two strides: each step's actions mix this query's chunk and the previous one's
    second half, weights 1 and exp(-decay); the gripper stays a vote, open or closed."""
    import dataclasses

    policy = _tiny_policy(16, 4)
    policy.config = dataclasses.replace(policy.config, binary_actions=(3,))
    decay = 0.5
    agent = ClosedLoopAgent(policy, StandInBackbone(16), ensemble=decay)
    first = np.zeros((16, 4))
    first[:, 3] = 1.0
    second = np.ones((16, 4))
    second[:, 3] = -1.0
    np.testing.assert_array_equal(agent._blend(first, first=True), first[:STRIDE])
    out = agent._blend(second, first=False)  # blends second[:8] (weight 1) with first[8:] (weight e^-0.5)
    w = np.exp(-decay)
    np.testing.assert_allclose(out[:, :3], 1.0 / (1.0 + w))
    np.testing.assert_array_equal(out[:, 3], -1.0)  # the newer chunk outweighs: open
    plain = ClosedLoopAgent(policy, StandInBackbone(16))
    np.testing.assert_array_equal(plain._blend(second, first=False), second[:STRIDE])
    with pytest.raises(ValueError, match="ensemble"):
        ClosedLoopAgent(policy, StandInBackbone(16), ensemble=-1.0)


def test_stand_in_evaluate_deterministic_with_video(stand_in_run, tmp_path):
    videos = tmp_path / "videos"
    threads = torch.get_num_threads()
    a = evaluate(stand_in_run, episodes=1, seed=5_000, progress=False, max_steps=MAX_STEPS, video_dir=videos)
    b = evaluate(stand_in_run, episodes=1, seed=5_000, progress=False, max_steps=MAX_STEPS)
    assert a["episodes"][0]["action_digest"] == b["episodes"][0]["action_digest"]
    assert a["episodes"][0]["steps"] == b["episodes"][0]["steps"] == MAX_STEPS  # random policy: truncated
    path = videos / "seed_5000.mp4"
    assert a["episodes"][0]["video"] == str(path) and path.stat().st_size > 0
    assert torch.get_num_threads() == threads  # the in-process run's 1 thread is undone afterwards
    with pytest.warns(UserWarning, match=f"trained on frames every {STRIDE} steps"):  # between its frames
        c = evaluate(stand_in_run, episodes=1, seed=5_000, progress=False, max_steps=MAX_STEPS, replan=4)
    assert c["replan"] == 4 and a["replan"] == STRIDE and c["episodes"][0]["queries"] == 5


def test_replanning_between_the_training_frames_is_flagged():
    from halo_policy.eval.runner import untrained_offsets_warning

    assert "--frame-every 4 and retrain" in untrained_offsets_warning(4, 8, 8)
    assert "--frame-every 2" in untrained_offsets_warning(2, 8, 4)
    for replan, frame_every in ((8, 8), (4, 4), (4, 2), (2, 1), (4, None)):  # covered, or not recorded
        assert untrained_offsets_warning(replan, 8, frame_every) is None


def test_training_seeds_refused(stand_in_run):
    with pytest.raises(ValueError, match=r"training seeds \[0, 100\)"):
        evaluate(stand_in_run, episodes=2, seed=50, progress=False, max_steps=MAX_STEPS)
    with pytest.raises(ValueError, match=r"seed 98 .*inside the training seeds.*pass --seed 100"):  # 99 too
        evaluate(stand_in_run, episodes=3, seed=98, progress=False, max_steps=MAX_STEPS)
    ok = evaluate(stand_in_run, episodes=1, seed=100, progress=False, max_steps=STRIDE)  # just past them
    assert ok["episodes"][0]["seed"] == 100 and ok["episodes"][0]["queries"] == 1


def test_eval_out_that_is_a_directory_or_another_file_is_refused_before_evaluating(stand_in_run, tmp_path,
                                                                                   capsys, monkeypatch):
    from halo_policy import cli

    monkeypatch.setattr(runner, "evaluate", lambda *a, **k: pytest.fail("evaluated before --out was checked"))
    config = stand_in_run / "config.json"
    before = config.read_bytes()
    for out, needle in ((tmp_path, "is a directory"), (config, "not an evaluation written by `halo eval`")):
        assert cli.main(["eval", "--run", str(stand_in_run), "--episodes", "1", "--out", str(out), "--no-progress"]) == 2
        err = capsys.readouterr().err.strip()
        assert len(err.splitlines()) == 1 and needle in err
    assert config.read_bytes() == before



def test_a_run_naming_an_unknown_policy_is_refused(stand_in_run):
    config = stand_in_run / "config.json"
    saved = json.loads(config.read_text())
    saved["policy"]["policy"] = "foo"
    config.write_text(json.dumps(saved))
    with pytest.raises(ValueError, match=r"config\.json: unknown policy 'foo' \(known: halo, "):
        evaluate(stand_in_run, episodes=1, progress=False)

def test_other_task_refused(stand_in_run):
    with pytest.raises(ValueError, match="RetrieveObject-v1.*HeatStove-v1"):
        evaluate(stand_in_run, task="HeatStove-v1", episodes=1, progress=False)


def test_bad_arguments_refused(stand_in_run):
    for kw in ({"episodes": 0}, {"workers": 0}, {"max_steps": 0}, {"seed": -1}):
        with pytest.raises(ValueError):
            evaluate(stand_in_run, progress=False, **kw)


def test_backbone_that_does_not_fit_the_policy_is_refused(stand_in_run, monkeypatch):
    monkeypatch.setattr(runner, "load_backbone", lambda name, weights: StandInBackbone(8))  # policy wants 16
    with pytest.raises(ValueError, match=r"backbone gives tokens of shape \(4, 8\).*\(4, 16\)"):
        evaluate(stand_in_run, episodes=1, progress=False, max_steps=MAX_STEPS)


def test_weights_choice_names_the_files(stand_in_run):
    assert runner.weights_file("last") == LAST and runner.weights_file("best") == BEST
    with pytest.raises(ValueError, match="'best' or 'last'"):
        runner.evaluate(stand_in_run, episodes=1, weights="final", progress=False)
    (stand_in_run / LAST).unlink()  # a run killed before its first epoch ended has no last weights
    with pytest.raises(Exception, match="last.safetensors"):
        runner.evaluate(stand_in_run, episodes=1, progress=False)


def test_gripper_closes_of_the_expert_and_their_summary(tmp_path):
    """The expert's grasps, recorded as the closed loop records a policy's: each close of the
    gripper with every object's offset from the hand and what rose after it. The expert closes
    centred on the block (within the NEAR margin) and picks it up; the summary says so."""
    from halo_policy.analysis.grasps import format_grasps, grasp_summary, plot_grasps
    from halo_policy.envs.registry import make_env
    from halo_policy.eval.runner import GripperCloses

    env = make_env("ReturnToContainer-v1", "quick", render_every=1000)
    try:
        env.reset(seed=3)
        expert = env.task.make_expert(np.random.default_rng([3, 1]))
        closes = GripperCloses()
        for step in range(400):
            action = expert.act()
            closes.observe(env, step, action)
            _, _, terminated, truncated, info = env.step(action)
            if terminated or truncated:
                break
        closes.finish(env)
    finally:
        env.close()
    assert info["success"]
    picks = [c for c in closes.records if "block" in (c["lifted"] or [])]
    assert len(picks) == 2  # from its plate, then from the sink
    for c in picks:
        dx, dy, dz = c["offsets"]["block"]
        assert abs(dx) < 0.01 and abs(dy) < 0.01 and 0.04 < -dz < 0.08
    result = {"task": "ReturnToContainer-v1", "episodes": [{"seed": 3, "success": True, "closes": closes.records}]}
    summary = grasp_summary(result, "block")
    assert summary["groups"]["picked"]["closes"] == 2 and summary["groups"]["picked"]["centred"] == 1.0
    assert "picked" in format_grasps(summary)
    assert plot_grasps(summary, tmp_path / "grasps.png").stat().st_size > 0
    with pytest.raises(ValueError, match="'lid' is not annotated.*'block'"):
        grasp_summary(result, "lid")
    with pytest.raises(ValueError, match="no gripper closes"):
        grasp_summary({"episodes": [{"seed": 0, "success": False, "closes": []}]}, "block")


def test_evaluation_device_is_chosen_clearly_and_cuda_gives_the_cpu_episode(real_run, real_result):
    """`halo eval --device`: cpu by default; cuda refused where there is none; on a GPU the same
    episodes as on the CPU (the actions may differ in the last float bits, the outcomes not)."""
    assert real_result["device"] == "cpu"
    if not torch.cuda.is_available():
        with pytest.raises(ValueError, match="no CUDA device here"):
            evaluate(real_run, episodes=1, progress=False, max_steps=MAX_STEPS, device="cuda")
        pytest.skip("no CUDA device: the GPU half of this test runs where one is")
    gpu = evaluate(real_run, episodes=2, workers=2, progress=False, max_steps=MAX_STEPS, device="cuda")
    assert gpu["device"].startswith("cuda") and gpu["workers"] == 1
    for a, b in zip(real_result["episodes"], gpu["episodes"]):
        assert (a["seed"], a["success"], a["steps"]) == (b["seed"], b["success"], b["steps"])
