"""Training on the feature cache: a run directory, exact resume, DDP replicas equal, clear errors."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
from safetensors.torch import load_file

from halo_policy.data.collect import CollectionSpec, collect
from halo_policy.train import checkpoint as ckpt
from halo_policy.train.loop import TRAIN_PRESETS, TrainConfig, TrainSpec, train

SPARSE = 8  # frames once a stride: these tests do not test the recipe's every-step frames, and run 8x less

TINY = {"d_model": 32, "n_local_layers": 1, "n_retrieval_layers": 1, "text_buckets": 256, "horizon": 8}
FAST = {"batch_size": 2, "queries_per_episode": 4, "warmup_epochs": 1, "val_fraction": 0.25}


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    out = tmp_path_factory.mktemp("train_data")
    collect(CollectionSpec("RetrieveObject-v1", "quick", episodes=4, out=out, frame_every=SPARSE), progress=False)
    return out


def run(data, out, epochs, resume=False, policy="halo"):
    return train(TrainSpec(data=data, out=out, policy=policy, progress=False, resume=resume,
                           train_overrides=FAST | {"epochs": epochs}, policy_overrides=TINY))


def test_run_directory_and_loss(data, tmp_path):
    result = run(data, tmp_path / "run", epochs=3)
    for name in (ckpt.CONFIG, ckpt.BEST, ckpt.LAST, ckpt.STATE):
        assert (tmp_path / "run" / name).is_file()
    config = json.loads((tmp_path / "run" / ckpt.CONFIG).read_text())
    assert config["policy"]["policy"] == "halo" and config["train"]["epochs"] == 3
    assert config["data"]["task"] == "RetrieveObject-v1" and config["data"]["train_seeds"] == [0, 4]
    assert config["data"]["frame_every"] == SPARSE  # what the demonstrations recorded, for `halo eval --replan`
    assert set(config["data"]["train_episodes"]).isdisjoint(config["data"]["val_episodes"])
    assert result["steps"] == 3 * 2 and result["best_val_l1"] < 5.0
    assert any((tmp_path / "run" / "tb").iterdir())
    policy, _ = ckpt.load_policy(tmp_path / "run")
    assert not policy.training and float(policy.action_std.min()) > 0


def test_early_stopping_and_the_quick_preset_that_never_stops_early(data, tmp_path):
    """With no better validation after the first epoch (a learning rate too small to move the
    weights), patience 1 stops at epoch 2; the quick preset's 0 trains every epoch asked for."""
    frozen = FAST | {"epochs": 4, "lr": 1e-12}
    stopped = train(TrainSpec(data=data, out=tmp_path / "a", progress=False, policy_overrides=TINY,
                              train_overrides=frozen | {"early_stop_epochs": 1}))
    assert (stopped["epochs"], stopped["stop"]) == (2, "early_stop")
    assert TRAIN_PRESETS["quick"].early_stop_epochs == 0
    full = train(TrainSpec(data=data, out=tmp_path / "b", progress=False, policy_overrides=TINY,
                           train_overrides=frozen | {"early_stop_epochs": 0}))
    assert full["epochs"] == 4 and full["stop"] != "early_stop"
    with pytest.raises(ValueError, match="early_stop_epochs"):
        TrainConfig(early_stop_epochs=-1)
    with pytest.raises(ValueError, match="max_minutes must be >= 0, got -1"):  # 0 is no limit, -1 is a typo
        TrainConfig(max_minutes=-1)


@pytest.mark.parametrize("killed", ["after the second checkpoint", "between its weights and its trainer state"])
def test_resume_continues_exactly(data, tmp_path, monkeypatch, killed):
    import halo_policy.train.loop as loop

    run(data, tmp_path / "straight", epochs=4)
    real_save, calls = ckpt.save_trainer_state, []

    def dies_at_the_second_checkpoint(*args, **kwargs):
        calls.append(1)
        if len(calls) == 2 and killed.startswith("between"):
            raise KeyboardInterrupt  # last.safetensors holds epoch 2, the trainer state still epoch 1
        real_save(*args, **kwargs)
        if len(calls) == 2:
            raise KeyboardInterrupt

    monkeypatch.setattr(loop.ckpt, "save_trainer_state", dies_at_the_second_checkpoint)
    with pytest.raises(KeyboardInterrupt):
        run(data, tmp_path / "killed", epochs=4)
    monkeypatch.setattr(loop.ckpt, "save_trainer_state", real_save)
    result = run(data, tmp_path / "killed", epochs=4, resume=True)
    assert result["epochs"] == 4
    a, b = load_file(tmp_path / "straight" / ckpt.LAST), load_file(tmp_path / "killed" / ckpt.LAST)
    assert a.keys() == b.keys()
    for key in a:
        assert (a[key] == b[key]).all(), key



def test_resume_after_the_dataset_changed_is_refused(data, tmp_path):
    import shutil

    changed = tmp_path / "data"
    shutil.copytree(data, changed)
    run(changed, tmp_path / "run", epochs=1)
    episodes = sorted((changed / "episodes").glob("*.h5"))
    episodes[-1].unlink()  # the last episode is gone: the split would change under the run
    with pytest.raises(ckpt.CheckpointError, match=r"dataset changed since the run started \(its (train|val) episodes: lost \[3\]"):
        run(changed, tmp_path / "run", epochs=2, resume=True)


TRAIN_IN_A_PROCESS = """
import json, sys
from halo_policy.train.loop import TrainSpec, train
data, out, train_overrides, policy_overrides = sys.argv[1], sys.argv[2], json.loads(sys.argv[3]), json.loads(sys.argv[4])
train(TrainSpec(data=data, out=out, policy="halo", progress=False, train_overrides=train_overrides,
                policy_overrides=policy_overrides))
"""


def test_kill_9_at_random_points_then_resume_gives_the_uninterrupted_weights_byte_for_byte(data, tmp_path):
    """A property test: `kill -9` at a random moment of a training process (HALO_KILL_TRIALS trials, 3
    by default; 20 were run when this test was written), then --resume, or a fresh start where the
    process died before its first checkpoint. Each trial draws k in 0..epochs-1 and kills the process
    a random fraction of an epoch after its k-th checkpoint (k = 0: during its start-up), so the kills
    fall in every epoch and, now and then, inside a checkpoint's writes."""
    import random
    import signal
    import time

    epochs = 6

    def start(out):
        return subprocess.Popen([sys.executable, "-c", TRAIN_IN_A_PROCESS, str(data), str(out),
                                 json.dumps(FAST | {"epochs": epochs}), json.dumps(TINY)])

    def watch(proc, out, until=None):  # seconds from now at which each new trainer state appeared
        t0, seen, times = time.perf_counter(), None, []
        while proc.poll() is None and (until is None or len(times) < until):
            try:
                stamp = (out / ckpt.STATE).stat().st_mtime_ns
            except FileNotFoundError:
                stamp = None
            if stamp is not None and stamp != seen:
                seen = stamp
                times.append(time.perf_counter() - t0)
            time.sleep(0.001)
        return times

    proc = start(tmp_path / "straight")
    times = watch(proc, tmp_path / "straight")
    assert proc.wait() == 0 and len(times) == epochs
    epoch = (times[-1] - times[0]) / (epochs - 1)
    want = load_file(tmp_path / "straight" / ckpt.LAST)
    rng = random.Random(0)
    for trial in range(int(os.environ.get("HALO_KILL_TRIALS", "3"))):
        out, k = tmp_path / f"killed{trial}", rng.randrange(epochs)
        proc = start(out)
        if k == 0:
            time.sleep(rng.uniform(0.0, times[0]))
        else:
            watch(proc, out, until=k)
            time.sleep(rng.uniform(0.0, epoch))
        proc.send_signal(signal.SIGKILL)
        proc.wait()
        reached = ckpt.load_trainer_state(out / ckpt.STATE)["loop"]["epoch"] if (out / ckpt.STATE).exists() else 0
        print(f"trial {trial}: killed with {reached} of {epochs} epochs checkpointed")  # pytest -s shows where
        result = run(data, out, epochs=epochs, resume=(out / ckpt.STATE).exists())
        assert result["epochs"] == epochs
        got = load_file(out / ckpt.LAST)
        assert got.keys() == want.keys() and all(bool((got[n] == want[n]).all()) for n in want), f"trial {trial}"


class _RunsCode:
    """Unpickling this calls os.system: what a crafted trainer_state.pt in a received run would do."""

    def __init__(self, marker):
        self.marker = marker

    def __reduce__(self):
        import os

        return os.system, (f"touch {self.marker}",)


def test_a_crafted_or_truncated_trainer_state_is_refused_and_runs_nothing(data, tmp_path):
    import torch

    run(data, tmp_path / "run", epochs=1)
    # this version writes no pickle: tensors in a safetensors file, the rest as JSON in its header
    state = tmp_path / "run" / ckpt.STATE
    assert state.read_bytes()[8:9] == b"{" and not (tmp_path / "run" / ckpt.LEGACY_STATE).exists()
    # a run saved before that: its pickle is read with weights_only, so crafted code does not run
    state.unlink()
    legacy, marker = tmp_path / "run" / ckpt.LEGACY_STATE, tmp_path / "ran"
    torch.save({"loop": _RunsCode(marker)}, legacy)
    with pytest.raises(ckpt.CheckpointError, match="trainer_state.pt is not a trainer state"):
        run(data, tmp_path / "run", epochs=1, resume=True)
    assert not marker.exists()
    legacy.unlink()
    run(data, tmp_path / "other", epochs=1)
    good = (tmp_path / "other" / ckpt.STATE).read_bytes()
    state.write_bytes(good[: len(good) // 2])
    with pytest.raises(ckpt.CheckpointError, match="cannot resume: .*trainer_state.safetensors is not a trainer state"):
        run(data, tmp_path / "run", epochs=1, resume=True)


def test_a_run_saved_by_the_previous_version_resumes_exactly(data, tmp_path, monkeypatch):
    """Runs saved before 2026-12-24 hold trainer_state.pt (a weights-only pickle, without the weights):
    --resume reads it with last.safetensors, and continues as an uninterrupted run."""
    import torch

    import halo_policy.train.loop as loop

    run(data, tmp_path / "straight", epochs=2)
    real_save = ckpt.save_trainer_state

    def then_killed(*args, **kwargs):
        real_save(*args, **kwargs)
        raise KeyboardInterrupt

    monkeypatch.setattr(loop.ckpt, "save_trainer_state", then_killed)
    with pytest.raises(KeyboardInterrupt):
        run(data, tmp_path / "old", epochs=2)  # stopped after its first epoch
    monkeypatch.setattr(loop.ckpt, "save_trainer_state", real_save)
    state = ckpt.load_trainer_state(tmp_path / "old" / ckpt.STATE)
    del state["model"]
    torch.save(state, tmp_path / "old" / ckpt.LEGACY_STATE)
    (tmp_path / "old" / ckpt.STATE).unlink()
    assert run(data, tmp_path / "old", epochs=2, resume=True)["epochs"] == 2
    a, b = load_file(tmp_path / "straight" / ckpt.LAST), load_file(tmp_path / "old" / ckpt.LAST)
    assert all(bool((a[n] == b[n]).all()) for n in a)
    assert not (tmp_path / "old" / ckpt.LEGACY_STATE).exists()  # replaced by this version's state


def test_a_run_stopped_by_its_time_budget_resumes_with_a_larger_one(data, tmp_path):
    spec = TrainSpec(data=data, out=tmp_path / "run", progress=False, policy_overrides=TINY,
                     train_overrides=FAST | {"epochs": 3, "max_minutes": 1e-6})
    assert train(spec)["stop"] == "time_budget"
    import dataclasses

    with pytest.warns(UserWarning, match="ignores lr=1.0"):  # said, not silently dropped
        resumed = train(dataclasses.replace(spec, resume=True, train_overrides={"max_minutes": 30.0, "lr": 1.0}))
    assert resumed["stop"] == "epochs" and resumed["epochs"] == 3
    saved = json.loads((tmp_path / "run" / ckpt.CONFIG).read_text())["train"]
    assert saved["max_minutes"] == 30.0 and saved["lr"] == TRAIN_PRESETS["quick"].lr  # the rest as it was


def test_a_run_saved_with_removed_options_off_resumes_and_one_trained_with_them_is_refused(data, tmp_path):
    """A run saved before the object loss, pixel keypoints, box reader and text layers were removed
    carries their fields: left off, it resumes and loads; trained with one, it is refused naming it."""
    run(data, tmp_path / "run", epochs=1)
    config = tmp_path / "run" / ckpt.CONFIG
    saved = json.loads(config.read_text())
    saved["train"] |= {"epochs": 2, "object_weight": 0.0}
    saved["policy"] |= {"text_layers": 0, "object_dim": 0, "pixel_keypoints": 0, "pixel_size": 32,
                        "box_reader": False, "box_reader_iters": 1500, "box_reader_objects": [],
                        "box_copy": False, "box_relation": False}
    config.write_text(json.dumps(saved))
    assert run(data, tmp_path / "run", epochs=2, resume=True)["epochs"] == 2
    ckpt.load_policy(tmp_path / "run")
    saved = json.loads(config.read_text()) | {"train": saved["train"] | {"epochs": 3}}
    for section, name, on in (("train", "object_weight", 1.0), ("policy", "box_reader", True)):
        config.write_text(json.dumps(saved | {section: saved[section] | {name: on}}))
        with pytest.raises(ValueError, match=f"trained with {name}, an option removed .*docs/experiments/"):
            run(data, tmp_path / "run", epochs=3, resume=True)


def test_a_dataset_without_its_manifest_is_refused_before_training(data, tmp_path):
    import shutil

    bare = tmp_path / "bare"
    shutil.copytree(data, bare)
    (bare / "dataset.json").unlink()
    with pytest.raises(ValueError, match="has no dataset.json naming its task"):
        run(bare, tmp_path / "run", epochs=1)
    assert not (tmp_path / "run" / ckpt.CONFIG).exists()


def test_existing_run_is_not_overwritten(data, tmp_path):
    run(data, tmp_path / "run", epochs=1)
    with pytest.raises(ValueError, match="--resume"):
        run(data, tmp_path / "run", epochs=1)


def test_checkpoint_of_another_policy_is_refused(data, tmp_path):
    run(data, tmp_path / "run", epochs=1, policy="no_memory")
    with pytest.raises(ckpt.CheckpointError, match="no_memory"):
        ckpt.load_policy(tmp_path / "run", expect_policy="halo")
    config = tmp_path / "run" / ckpt.CONFIG  # one saved by a version with an option this one lacks
    saved = json.loads(config.read_text())
    saved["policy"]["box_copy_digits"] = False
    config.write_text(json.dumps(saved))
    with pytest.raises(ckpt.CheckpointError, match=r"config\.json: .*does not know: box_copy_digits"):
        ckpt.load_policy(tmp_path / "run")


def test_dataset_without_cache_gets_one_built_and_stale_cache_is_rebuilt(data, tmp_path):
    from halo_policy.data.feature_cache import CacheError, open_cache
    from halo_policy.models.vision import build_backbone

    backbone = build_backbone()
    cache = open_cache(data, backbone.identity(), 64)  # built by the runs above
    assert cache.num_episodes == 4
    extra = tmp_path / "more"
    import shutil

    shutil.copytree(data, extra)
    collect(CollectionSpec("RetrieveObject-v1", "quick", episodes=5, out=extra, frame_every=SPARSE), progress=False)
    with pytest.raises(CacheError, match="episode_000004"):
        open_cache(extra, backbone.identity(), 64)


def test_ddp_two_processes_keep_equal_weights(data, tmp_path):
    out = tmp_path / "ddp"
    options = [f"--policy-option={k}={v}" for k, v in TINY.items()]
    import socket

    with socket.socket() as sock:  # a free port: a fixed one can be taken (it failed once in a full run)
        sock.bind(("127.0.0.1", 0))
        port = sock.getsockname()[1]
    cmd = [sys.executable, "-m", "torch.distributed.run", "--nproc_per_node=2", f"--master_port={port}",
           "-m", "halo_policy.cli", "train", "--data", str(data), "--out", str(out), "--epochs", "2",
           "--batch-size", "1", "--no-progress", *options]
    env = os.environ | {"OMP_NUM_THREADS": "1"}
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=300, env=env)
    assert proc.returncode == 0, proc.stderr[-3000:]
    summary = json.loads((out / "train_summary.json").read_text())
    assert summary["world_size"] == 2 and summary["ranks_equal"] is True
    assert Path(out / ckpt.BEST).is_file()


@pytest.fixture(scope="module")
def questions(data, tmp_path_factory):
    from halo_policy.vqa.generate import VQASpec, generate_vqa

    out = tmp_path_factory.mktemp("vqa") / "q.jsonl.gz"
    generate_vqa(VQASpec(data=data, out=out, questions_per_episode=60))
    return out


@pytest.mark.parametrize("schedule", ["cotrain", "pretrain"])
def test_vqa_cotraining_run_and_answer_evaluation(data, questions, tmp_path, schedule):
    from halo_policy.eval.vqa import evaluate_vqa

    out = tmp_path / "run"
    result = train(TrainSpec(data=data, out=out, progress=False, vqa=questions, policy_overrides=TINY,
                             train_overrides=FAST | {"epochs": 2, "vqa_schedule": schedule, "vqa_pretrain_epochs": 1,
                                                     "vqa_questions": 4}))
    assert result["epochs"] == 2  # pretraining never stops early: imitation had not started
    config = json.loads((out / ckpt.CONFIG).read_text())
    assert config["policy"]["answer_vocab"] > 1 and config["vqa"] == str(questions.resolve())
    policy, _ = ckpt.load_policy(out)
    assert policy.text_head is not None and int(policy.answer_ids[1]) >= 0
    from halo_policy.models.text import encode_text
    from halo_policy.vqa import load_vqa

    trained = set(config["data"]["train_episodes"])  # the vocabulary is the training answers' tokens alone
    tokens = {i for r in load_vqa(questions, data).records if r.episode in trained for i in encode_text(r.answer, 10_000)}
    assert policy.answer_ids.tolist()[1:] == sorted(tokens)
    scores = evaluate_vqa(out, progress=False)
    assert scores["episodes"] == config["data"]["val_episodes"] and scores["pairs"] > 0
    assert set(scores["families"]) <= {"counting", "location", "events", "time_frame", "relation"}
    for fam, m in scores["families"].items():  # the kinds split each family's pairs
        assert sum(k["pairs"] for name, k in scores["kinds"].items() if name.startswith(fam + "/")) == m["pairs"]
    assert all(isinstance(a["predicted"], str) for a in scores["answers"])
    if schedule == "cotrain":  # the training episodes, to set memorisation beside held-out answers
        seen = evaluate_vqa(out, progress=False, split="train")
        assert seen["episodes"] == config["data"]["train_episodes"] and seen["split"] == "train"
        assert {a["episode"] for a in seen["answers"]} <= set(config["data"]["train_episodes"])
        with pytest.raises(ValueError, match="not the run's dataset"):
            evaluate_vqa(out, data_dir=tmp_path, progress=False, split="train")


def test_question_file_of_another_dataset_is_refused(data, questions, tmp_path):
    import shutil

    other = tmp_path / "other"
    shutil.copytree(data, other)
    collect(CollectionSpec("RetrieveObject-v1", "quick", episodes=5, out=other, frame_every=SPARSE), progress=False)
    with pytest.raises(ValueError, match="another dataset"):
        train(TrainSpec(data=other, out=tmp_path / "run", progress=False, vqa=questions, policy_overrides=TINY,
                        train_overrides=FAST | {"epochs": 1}))


def test_a_run_trained_on_a_removed_v0_task_is_refused_naming_the_v1_id(tmp_path):
    (tmp_path / ckpt.CONFIG).write_text(json.dumps({"data": {"task": "RetrieveObject-v0"}, "policy": {}}))
    with pytest.raises(ckpt.CheckpointError, match=r"RetrieveObject-v0.*RetrieveObject-v1"):
        ckpt.read_config(tmp_path)


def test_device_is_chosen_clearly_and_cuda_trains_in_bf16_where_present(data, tmp_path, capsys):
    import torch

    from halo_policy.cli import main
    from halo_policy.train.loop import resolve_device

    assert resolve_device("cpu") == torch.device("cpu")
    assert resolve_device("auto").type == ("cuda" if torch.cuda.is_available() else "cpu")
    with pytest.raises(ValueError, match="--device must be auto, cpu, cuda or cuda:N, got 'gpu'"):
        resolve_device("gpu")
    if not torch.cuda.is_available():
        code = main(["train", "--data", str(data), "--out", str(tmp_path / "r"), "--device", "cuda", "--epochs", "1",
                     "--no-progress"])
        assert code == 2 and "no CUDA device here" in capsys.readouterr().err
        pytest.skip("no CUDA device: the GPU half of this test runs where one is")
    result = train(TrainSpec(data=data, out=tmp_path / "gpu", progress=False, device="cuda",
                             train_overrides=FAST | {"epochs": 2}, policy_overrides=TINY))
    assert result["epochs"] == 2 and result["best_val_l1"] < 5.0
    policy, _ = ckpt.load_policy(tmp_path / "gpu")  # weights saved on the CPU
    assert next(policy.parameters()).device.type == "cpu"
