"""Import (robomimic, LeRobot v3), export (LeRobot v3 read back independently), VQA perception plug-ins.

Source datasets are built on the fly: robomimic-style HDF5 with h5py, LeRobot-style directories with
tests/lerobot_format.py (pyarrow + PyAV, independent of the importer and exporter).
"""

from __future__ import annotations

import json
import threading
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path

import h5py
import numpy as np
import pytest

from halo_policy.cli import main
from halo_policy.data import DatasetError, DatasetStore, read_episode, validate_dataset
from halo_policy.data.export_lerobot import export_lerobot
from halo_policy.data.importers import DataImportError, ImportSpec, run_import
from lerobot_format import LeRobotReader, write_lerobot

SPARSE = 8  # frames once a stride: these tests do not test the recipe's every-step frames, and run 8x less

TINY = {"d_model": 32, "n_local_layers": 1, "n_retrieval_layers": 1, "text_buckets": 256, "horizon": 8}
TWO_STEPS = {"epochs": 1, "batch_size": 1, "queries_per_episode": 4, "warmup_epochs": 1, "val_fraction": 0.34,
             "augment_copies": 0}


def scene(T: int, h: int, w: int, seed: int) -> np.ndarray:
    """A moving square on a gradient: frames differ from step to step (alignment is checkable)."""
    rng = np.random.default_rng(seed)
    base = np.zeros((h, w, 3), np.uint8)
    base[..., 0] = np.linspace(30, 200, w)[None, :]
    base[..., 2] = np.linspace(200, 30, h)[:, None]
    out = np.repeat(base[None], T, axis=0)
    y, x = rng.integers(0, h // 2), rng.integers(0, w // 2)
    for t in range(T):
        yy, xx = (y + t) % (h - 12), (x + 2 * t) % (w - 12)
        out[t, yy:yy + 12, xx:xx + 12] = (250, 250, 40)
    return out


def write_robomimic(path: Path, lengths=(20, 17, 23), size=84, drop=None, bad_shape=None, lang=None) -> Path:
    with h5py.File(path, "w") as f:
        data = f.create_group("data")
        data.attrs["env_args"] = json.dumps({"env_name": "Lift", "env_kwargs": {"control_freq": 20}})
        data.attrs["total"] = sum(lengths)
        for i, T in enumerate(lengths):
            g = data.create_group(f"demo_{i}")
            g.attrs["num_samples"] = T
            if lang:
                g.attrs["language_instruction"] = lang
            rng = np.random.default_rng(i)
            g["actions"] = rng.uniform(-1, 1, (T, 7)).astype(np.float32)
            obs = g.create_group("obs")
            obs["agentview_image"] = scene(T, size, size, i)
            obs["robot0_eye_in_hand_image"] = scene(T, size, size, 100 + i)
            obs["robot0_eef_pos"] = rng.normal(size=(T, 3))
            obs["robot0_eef_quat"] = rng.normal(size=(T, 4))
            obs["robot0_gripper_qpos"] = rng.normal(size=(T, 2))
            obs["object"] = rng.normal(size=(T, 10))
            if drop == (i, "robot0_eef_pos"):
                del obs["robot0_eef_pos"]
            if bad_shape == i:
                del obs["agentview_image"]
                obs["agentview_image"] = np.zeros((T, size, size), np.uint8)
    return path


def lerobot_episodes(lengths=(24, 19, 21), h=48, w=64) -> list[dict]:
    out = []
    for i, T in enumerate(lengths):
        rng = np.random.default_rng(10 + i)
        out.append({"task": "pick up the cube" if i % 2 == 0 else "put the cube in the bowl",
                    "state": rng.normal(size=(T, 6)).astype(np.float32),
                    "action": rng.uniform(-1, 1, (T, 6)).astype(np.float32),
                    "images": {"observation.images.front": scene(T, h, w, i),
                               "observation.images.wrist": scene(T, h, w, 50 + i)}})
    return out


def train_two_steps(data: Path, out: Path, proprio: int, action: int) -> dict:
    from halo_policy.train.loop import TrainSpec, train

    result = train(TrainSpec(data=data, out=out, progress=False, train_overrides=TWO_STEPS, policy_overrides=TINY))
    config = json.loads((out / "config.json").read_text())["policy"]  # the sizes come from the data
    assert (config["proprio_dim"], config["action_dim"]) == (proprio, action)
    return result


def no_episodes(out: Path) -> bool:
    return not DatasetStore(out).episode_paths() and not DatasetStore(out).partial_paths()


# ----------------------------------------------------------------------------- robomimic


def test_robomimic_import_keeps_values_and_trains(tmp_path):
    src = write_robomimic(tmp_path / "lift.hdf5")
    out = tmp_path / "lift"
    assert main(["data", "import", "--from", "robomimic", str(src), "--out", str(out), "--image-size", "64",
                 "--no-progress"]) == 0
    assert not [p for p in validate_dataset(out, check_data=True) if p.severity == "error"]
    manifest = DatasetStore(out).read_manifest()
    assert manifest["annotations"] is False and manifest["fps"] == 20.0 and manifest["import_complete"] is True
    assert manifest["proprio_dim"] == 9 and manifest["action_dim"] == 7 and manifest["episodes"] == 3
    with h5py.File(src) as f:
        for i, T in enumerate((20, 17, 23)):
            ep = read_episode(out / "episodes" / f"episode_{i:06d}.h5")
            demo = f[f"data/demo_{i}"]
            assert ep.instruction == "Lift" and ep.num_steps == T and ep.cameras == ["agentview", "wrist"]
            np.testing.assert_array_equal(ep.actions, demo["actions"][()])
            want = np.concatenate([demo[f"obs/{k}"][()] for k in
                                   ("robot0_eef_pos", "robot0_eef_quat", "robot0_gripper_qpos")], 1)
            np.testing.assert_allclose(ep.proprio, want.astype(np.float32))
            assert ep.frames["agentview"].shape == (T, 64, 64, 3) and ep.object_names == [] and ep.events == []
            from PIL import Image  # an area resize of the same source frame

            small = np.asarray(Image.fromarray(demo["obs/agentview_image"][5]).resize((64, 64), Image.BOX))
            np.testing.assert_array_equal(ep.frames["agentview"][5], small)
    result = train_two_steps(out, tmp_path / "run", 9, 7)
    assert result["steps"] == 2 and np.isfinite(result["best_val_l1"])


def test_robomimic_errors_name_episode_and_key_and_write_nothing(tmp_path):
    src = write_robomimic(tmp_path / "a.hdf5", drop=(2, "robot0_eef_pos"))
    with pytest.raises(DataImportError, match=r"demo_2.*robot0_eef_pos"):
        run_import(ImportSpec("robomimic", src, tmp_path / "a", image_size=64, progress=False))
    assert no_episodes(tmp_path / "a")

    src = write_robomimic(tmp_path / "b.hdf5", bad_shape=1)
    with pytest.raises(DataImportError, match=r"demo_1.*agentview_image.*shape"):
        run_import(ImportSpec("robomimic", src, tmp_path / "b", image_size=64, progress=False))
    assert no_episodes(tmp_path / "b")

    src = write_robomimic(tmp_path / "c.hdf5")
    cut = tmp_path / "cut.hdf5"
    cut.write_bytes(src.read_bytes()[: src.stat().st_size // 3])
    with pytest.raises(DataImportError, match=r"cut\.hdf5.*(truncated|corrupted)"):
        run_import(ImportSpec("robomimic", cut, tmp_path / "c", image_size=64, progress=False))

    with pytest.raises(DataImportError, match=r"demo_0: missing key 'demo_0/obs/nope'"):
        run_import(ImportSpec("robomimic", src, tmp_path / "d", state_keys=["nope"], progress=False))
    # one CLI line, exit 2, no traceback
    assert main(["data", "import", "--from", "robomimic", str(cut), "--out", str(tmp_path / "e")]) == 2


def test_import_resumes_and_refuses_another_source(tmp_path):
    src = write_robomimic(tmp_path / "lift.hdf5", lang="lift the red cube")
    out = tmp_path / "out"
    first = run_import(ImportSpec("robomimic", src, out, image_size=64, episodes=2, progress=False))
    assert first["imported_now"] == 2
    again = run_import(ImportSpec("robomimic", src, out, image_size=64, progress=False))
    assert again["imported_now"] == 1 and again["already_there"] == 2
    assert read_episode(out / "episodes" / "episode_000002.h5").instruction == "lift the red cube"
    with pytest.raises(DataImportError, match="source"):
        run_import(ImportSpec("robomimic", src, out, image_size=64, cameras={"agentview": "agentview_image",
                                                                            "wrist": "agentview_image"},
                              progress=False))
    with pytest.raises(DataImportError, match="image_size"):
        run_import(ImportSpec("robomimic", src, out, image_size=32, progress=False))
    other = tmp_path / "junk"
    other.mkdir()
    (other / "notes.txt").write_text("mine")
    with pytest.raises(DataImportError, match="not a HALO dataset"):
        run_import(ImportSpec("robomimic", src, other, image_size=64, progress=False))


# ----------------------------------------------------------------------------- LeRobot


def test_lerobot_import_matches_source_and_trains(tmp_path):
    eps = lerobot_episodes()
    src = write_lerobot(tmp_path / "so100", eps, fps=30)
    out = tmp_path / "imported"
    summary = run_import(ImportSpec("lerobot", src, out, image_size=48, progress=False))
    assert summary["cameras"] == ["front", "wrist"] and summary["fps"] == 30.0  # the source's names
    assert not [p for p in validate_dataset(out, check_data=True) if p.severity == "error"]
    for i, e in enumerate(eps):
        ep = read_episode(out / "episodes" / f"episode_{i:06d}.h5")
        assert ep.instruction == e["task"]
        np.testing.assert_array_equal(ep.actions, e["action"])
        np.testing.assert_array_equal(ep.proprio, e["state"])
        want = e["images"]["observation.images.front"][:, :, 8:56]  # 48x64 centre-cropped to 48x48
        err = np.abs(ep.frames["front"].astype(int) - want).mean(axis=(1, 2, 3))
        assert err.max() < 6, err
        # every frame is nearer its own source frame than the neighbouring one: no off-by-one
        shifted = np.abs(ep.frames["front"][1:].astype(int) - want[:-1]).mean(axis=(1, 2, 3))
        assert np.all(err[1:] < shifted)
    result = train_two_steps(out, tmp_path / "run", 6, 6)
    assert result["steps"] == 2
    assert json.loads((tmp_path / "run" / "config.json").read_text())["data"]["cameras"] == ["front", "wrist"]


def test_lerobot_truncated_video_and_missing_key(tmp_path):
    src = write_lerobot(tmp_path / "cut", lerobot_episodes(), truncate_video="observation.images.wrist")
    with pytest.raises(DataImportError, match=r"episode \d.*observation\.images\.wrist.*(truncated|cannot be opened)"):
        run_import(ImportSpec("lerobot", src, tmp_path / "out", image_size=48, progress=False))
    assert no_episodes(tmp_path / "out")
    src = write_lerobot(tmp_path / "ok", lerobot_episodes())
    with pytest.raises(DataImportError, match="observation.joints"):
        run_import(ImportSpec("lerobot", src, tmp_path / "out2", state_keys=["observation.joints"], progress=False))
    with pytest.raises(DataImportError, match="48x64.*--image-size"):
        run_import(ImportSpec("lerobot", src, tmp_path / "out3", progress=False))
    assert no_episodes(tmp_path / "out3")
    # the retry the error suggests, into the same --out, is not refused by what the refusal left
    assert run_import(ImportSpec("lerobot", src, tmp_path / "out3", image_size=48, progress=False))["episodes"] > 0


def test_lerobot_feature_key_that_would_become_a_path_is_refused(tmp_path):
    src = write_lerobot(tmp_path / "src", lerobot_episodes())
    info_path = src / "meta" / "info.json"
    info = json.loads(info_path.read_text())
    info["features"]["../../outside.wrist"] = info["features"].pop("observation.images.wrist")
    info_path.write_text(json.dumps(info))
    with pytest.raises(DataImportError, match=r"info\.json: feature key '\.\./\.\./outside\.wrist' is not a safe name"):
        run_import(ImportSpec("lerobot", src, tmp_path / "out", image_size=48, progress=False))
    assert no_episodes(tmp_path / "out")


# ----------------------------------------------------------------------------- export


@pytest.fixture(scope="module")
def recorded(tmp_path_factory):
    from halo_policy.data.collect import CollectionSpec, collect
    from halo_policy.vqa import VQASpec, generate_vqa

    out = tmp_path_factory.mktemp("recorded")
    collect(CollectionSpec("RetrieveObject-v1", "quick", episodes=2, out=out, frame_every=SPARSE), progress=False)
    generate_vqa(VQASpec(data=out, out=out / "vqa.jsonl.gz", questions_per_episode=40))
    return out


def test_export_lerobot_read_back_independently(recorded, tmp_path):
    from halo_policy.vqa import load_vqa

    out = tmp_path / "lerobot"
    assert main(["data", "export", "--to", "lerobot", str(recorded), "--out", str(out), "--no-progress"]) == 0
    r = LeRobotReader(out)
    assert r.info["codebase_version"] == "v3.0" and r.info["fps"] == 10 and isinstance(r.info["fps"], int)
    assert r.info["total_episodes"] == 2 and r.info["robot_type"] == "halo_sim_gripper"
    assert r.info["features"]["action"]["names"] == ["delta_x", "delta_y", "delta_z", "gripper"]
    assert len(r.info["features"]["observation.state"]["names"]) == 8
    assert not any(k.startswith("observation.") for k in ("image_is_fresh", "success") if k in r.info["features"])
    assert set(r.video_keys) == {"observation.images.agentview", "observation.images.wrist"}
    assert r.info["total_frames"] == len(r) and {"mean", "std", "min", "max", "count"} <= set(r.stats["action"])
    rows_by_ep: dict[int, list[dict]] = {}
    for row in r.data:
        rows_by_ep.setdefault(row["episode_index"], []).append(row)
    for i in range(2):
        ep = read_episode(recorded / "episodes" / f"episode_{i:06d}.h5")
        rows = sorted(rows_by_ep[i], key=lambda x: x["frame_index"])
        meta = r.episodes[i]
        assert len(rows) == ep.num_steps == meta["length"] and meta["tasks"] == [ep.instruction]
        assert r.tasks[rows[0]["task_index"]] == ep.instruction
        assert [x["index"] for x in rows] == list(range(meta["dataset_from_index"], meta["dataset_to_index"]))
        np.testing.assert_array_equal(np.array([x["action"] for x in rows], np.float32), ep.actions)
        np.testing.assert_array_equal(np.array([x["observation.state"] for x in rows], np.float32), ep.proprio)
        for cam in ep.cameras:
            steps = [int(s) for s in ep.frame_steps if s < ep.num_steps]
            got = r.frames(f"observation.images.{cam}", i, steps).astype(int)
            want = ep.frames[cam][: len(steps)].astype(int)
            err = np.abs(got - want).mean(axis=(1, 2, 3))
            assert err.max() < 6, err
            assert [x["image_is_fresh"] for x in rows].count(True) == len(steps)
        assert all(x["success"] for x in rows)
    # VQA pairs as per-frame language rows
    import pyarrow.parquet as pq

    vqa_rows = pq.read_table(out / r.info["halo"]["vqa"]["path"]).to_pylist()
    kept = load_vqa(recorded / "vqa.jsonl.gz", recorded).records
    assert len(vqa_rows) == len(kept) > 0
    for row, rec in zip(vqa_rows, kept):
        assert (row["question"], row["answer"], row["episode_index"]) == (rec.question, rec.answer, rec.episode)
        assert r.data[row["index"]]["episode_index"] == rec.episode
        assert r.data[row["index"]]["frame_index"] == min(rec.query_step, r.episodes[rec.episode]["length"] - 1)
    # refuses to overwrite; imports back
    assert main(["data", "export", "--to", "lerobot", str(recorded), "--out", str(out)]) == 2
    back = run_import(ImportSpec("lerobot", out, tmp_path / "back", progress=False))
    assert back["episodes"] == 2 and back["cameras"] == ["agentview", "wrist"]



def test_export_keeps_successful_episodes_renumbered_unless_told(recorded, tmp_path):
    import shutil

    import h5py

    data = tmp_path / "data"
    shutil.copytree(recorded, data, ignore=shutil.ignore_patterns("cache", "vqa.jsonl.gz*"))
    with h5py.File(data / "episodes" / "episode_000000.h5", "r+") as f:
        f.attrs["success"] = False  # a failed expert episode, which training skips
    shutil.copy(data / "episodes" / "episode_000001.h5", data / "episodes" / "episode_000003.h5")  # a gap at 2
    ok = export_lerobot(data, tmp_path / "ok", progress=False)
    r = LeRobotReader(tmp_path / "ok")
    assert ok["episodes"] == 2 and sorted(e["episode_index"] for e in r.episodes.values()) == [0, 1]
    assert all(row["success"] for row in r.data)
    every = export_lerobot(data, tmp_path / "all", progress=False, include_failed=True)
    r = LeRobotReader(tmp_path / "all")
    assert every["episodes"] == 3 and [row["success"] for row in r.data if row["frame_index"] == 0] == [False, True, True]
    with pytest.raises(DatasetError, match="integer rate: pass --fps"):
        export_lerobot(data, tmp_path / "odd", fps=7.5, progress=False)

# ----------------------------------------------------------------------------- VQA on imported data


@pytest.fixture(scope="module")
def imported(tmp_path_factory):
    root = tmp_path_factory.mktemp("imported")
    src = write_robomimic(root / "lift.hdf5", lengths=(24, 24), size=64, lang="lift the yellow square")
    run_import(ImportSpec("robomimic", src, root / "data", progress=False))
    return root / "data"


DETECTOR = '''
import numpy as np
from halo_policy.vqa.describe import EventMark
from halo_policy.vqa.perception import Detection

class YellowSquare:
    """A detector the user installed: here a colour threshold (any model fits behind the same methods)."""
    name = "yellow-threshold"

    def __init__(self, threshold=200):
        self.threshold = int(threshold)

    def detect(self, frames, camera):
        out = []
        for img in frames:
            mask = (img[..., 0] > self.threshold) & (img[..., 1] > self.threshold) & (img[..., 2] < 100)
            ys, xs = np.nonzero(mask)
            out.append([Detection("square", (xs.min(), ys.min(), xs.max(), ys.max()))] if len(xs) else [])
        return out

    def events(self, frames, frame_steps, instruction):
        return [EventMark("square_moved", int(frame_steps[len(frame_steps) // 2]))]

    def config(self):
        return {"threshold": self.threshold}
'''


def test_vqa_on_imported_data_needs_a_perception_plugin(imported, tmp_path, capsys):
    assert main(["vqa", "--data", str(imported), "--out", str(tmp_path / "q.jsonl")]) == 2
    err = capsys.readouterr().err
    assert "perception plug-in" in err and "--perception" in err and "robomimic" in err
    assert not (tmp_path / "q.jsonl").exists()


def test_vqa_with_a_detector_plugin(imported, tmp_path):
    from halo_policy.vqa import load_vqa

    (tmp_path / "my_detector.py").write_text(DETECTOR)
    out = tmp_path / "q.jsonl"
    assert main(["vqa", "--data", str(imported), "--out", str(out), "--questions-per-episode", "60",
                 "--perception", f"{tmp_path / 'my_detector.py'}:YellowSquare",
                 "--perception-option", "threshold=210"]) == 0
    data = load_vqa(out, imported)
    assert len(data) > 0 and data.header["describer"]["perception"] == {"threshold": 210}
    assert {r.family for r in data.records} & {"location", "counting", "events", "time_frame"}


class _FakeVision(BaseHTTPRequestHandler):
    """An OpenAI-compatible chat endpoint on loopback that 'sees' the yellow square by thresholding the PNG."""

    requests: list[dict] = []

    def do_POST(self):  # noqa: N802
        import base64
        import io

        from PIL import Image

        body = json.loads(self.rfile.read(int(self.headers["Content-Length"])))
        type(self).requests.append(body)
        parts = body["messages"][0]["content"]
        images = [np.asarray(Image.open(io.BytesIO(base64.b64decode(p["image_url"]["url"].split(",", 1)[1]))))
                  for p in parts if p["type"] == "image_url"]
        urls = [p["image_url"]["url"] for p in parts if p["type"] == "image_url"]
        assert all(u.startswith("data:image/png;base64,") for u in urls)
        if len(images) == 1:
            img = images[0]
            ys, xs = np.nonzero((img[..., 0] > 200) & (img[..., 1] > 200) & (img[..., 2] < 100))
            box = [int(xs.min()), int(ys.min()), int(xs.max()), int(ys.max())] if len(xs) else None
            objs = [{"name": "Square", "box": box}] if box else []
            content = json.dumps({"objects": objs})
        else:
            content = json.dumps({"events": [{"name": "square moved", "frame": 3}]})
        reply = {"id": "x", "object": "chat.completion", "created": 0, "model": body["model"],
                 "choices": [{"index": 0, "finish_reason": "stop",
                              "message": {"role": "assistant", "content": content}}],
                 "usage": {"prompt_tokens": 10, "completion_tokens": 5, "total_tokens": 15}}
        data = json.dumps(reply).encode()
        self.send_response(200)
        self.send_header("Content-Type", "application/json")
        self.send_header("Content-Length", str(len(data)))
        self.end_headers()
        self.wfile.write(data)

    def log_message(self, *args):
        pass


def test_openai_vision_perception_over_loopback(imported, tmp_path):
    from halo_policy.data import open_episode
    from halo_policy.vqa.perception import OpenAIVisionPerception, PerceptionDescriber

    server = ThreadingHTTPServer(("127.0.0.1", 0), _FakeVision)
    thread = threading.Thread(target=server.serve_forever, daemon=True)
    thread.start()
    try:
        url = f"http://127.0.0.1:{server.server_address[1]}/v1"
        make = lambda: PerceptionDescriber(OpenAIVisionPerception(  # noqa: E731
            model="vision-test", base_url=url, cache_dir=tmp_path / "cache", event_frames=4))
        with open_episode(DatasetStore(imported).episode_path(0)) as ep:
            desc = make().describe(ep, 0)
            frames = ep.read("frames/agentview")
        sent = len(_FakeVision.requests)
        assert sent == 24 * 2 + 1  # one per frame and camera, one for the events
        assert desc.object_names == ["square"] and desc.visible[:, 0, 0].all()
        assert [e.name for e in desc.events] == ["square_moved"] and desc.events[0].step == 3
        ys, xs = np.nonzero((frames[5, ..., 0] > 200) & (frames[5, ..., 1] > 200) & (frames[5, ..., 2] < 100))
        assert desc.box(5, "agentview", "square") == [xs.min(), ys.min(), xs.max(), ys.max()]
        with open_episode(DatasetStore(imported).episode_path(0)) as ep:
            again = make().describe(ep, 0)  # replayed from the cache: nothing sent
        assert len(_FakeVision.requests) == sent and again.object_names == desc.object_names
    finally:
        server.shutdown()
