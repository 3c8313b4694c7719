"""On-disk episode format: round trip, atomic writes, corruption reports, summary, video."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import h5py
import numpy as np
import pytest

from halo_policy.data import (
    DatasetError,
    DatasetStore,
    Episode,
    dataset_summary,
    format_problems,
    format_summary,
    open_episode,
    validate_dataset,
    write_episode,
    write_episode_video,
)
from halo_policy.data import store as store_mod

CAMERAS = ["agentview", "wrist"]


def make_episode(
    seed: int = 0, T: int = 20, F: int = 3, O: int = 2, H: int = 16, W: int = 16,
    success: bool = True, reactive: bool = False, task: str = "pick_remembered", preset: str = "tiny",
) -> Episode:
    rng = np.random.default_rng(seed)
    C = len(CAMERAS)
    return Episode(
        task=task,
        preset=preset,
        seed=seed,
        instruction="put the cube where the light was — ünïcode ok",
        success=success,
        cameras=list(CAMERAS),
        frames={cam: rng.integers(0, 256, (F, H, W, 3), dtype=np.uint8) for cam in CAMERAS},
        frame_steps=np.sort(rng.choice(T, F, replace=False)).astype(np.int32),
        proprio=rng.standard_normal((T, 9)).astype(np.float32),
        actions=rng.standard_normal((T, 7)).astype(np.float32),
        object_names=[f"obj{i}" for i in range(O)],
        object_positions=rng.standard_normal((T, O, 3)).astype(np.float32),
        object_boxes=rng.integers(-1, 16, (F, C, O, 4)).astype(np.int16),
        object_pixels=rng.integers(0, 200, (F, C, O)).astype(np.int32),
        gripper=rng.uniform(0, 0.08, T).astype(np.float32),
        cue_visible=rng.integers(0, 2, F).astype(bool),
        events=[{"name": "cue_off", "step": 3}, {"name": "grasp", "step": 11}],
        hidden={"target_slot": np.int64(1), "colors": ["red", "blue"]},
        decision_step=12,
        reactive=reactive,
        meta={"sim_dt": 0.002, "arr": np.arange(3)},
    )


def assert_episodes_equal(a: Episode, b: Episode) -> None:
    for name in ("task", "preset", "seed", "instruction", "success", "cameras", "object_names",
                 "events", "decision_step", "reactive"):
        assert getattr(a, name) == getattr(b, name), name
    # numpy values in hidden/meta come back as plain JSON values
    assert b.hidden == {"target_slot": 1, "colors": ["red", "blue"]}
    assert b.meta == {"sim_dt": 0.002, "arr": [0, 1, 2]}
    assert set(a.frames) == set(b.frames)
    for cam in a.cameras:
        assert b.frames[cam].dtype == np.uint8
        np.testing.assert_array_equal(a.frames[cam], b.frames[cam])
    for name, dtype in store_mod.ARRAY_DTYPES.items():
        got = getattr(b, name)
        assert got.dtype == dtype, name
        np.testing.assert_array_equal(getattr(a, name), got, err_msg=name)


def test_round_trip_every_field(tmp_path: Path) -> None:
    ep = make_episode()
    path = write_episode(tmp_path, 5, ep)
    assert path == tmp_path / "episodes" / "episode_000005.h5"
    with open_episode(path) as reader:
        loaded = reader.load()
        # lazy access: frames are an on-disk dataset, chunked per frame and compressed
        ds = reader.frames("agentview")
        assert isinstance(ds, h5py.Dataset)
        assert ds.chunks == (1, 16, 16, 3) and ds.compression in ("gzip", "lzf") and ds.shuffle
        np.testing.assert_array_equal(ds[1], ep.frames["agentview"][1])
        assert reader.num_steps == 20 and reader.num_frames == 3
        assert reader.image_shape("wrist") == (16, 16, 3)
        assert reader.attrs["format_version"] == 1
    assert_episodes_equal(ep, loaded)
    loaded.validate()


def test_round_trip_without_objects(tmp_path: Path) -> None:
    ep = make_episode(O=0)
    write_episode(tmp_path, 0, ep)
    loaded = DatasetStore(tmp_path).read_episode(0)
    assert loaded.object_names == []
    assert loaded.object_boxes.shape == (3, 2, 0, 4)


def test_write_rejects_inconsistent_episode(tmp_path: Path) -> None:
    ep = make_episode()
    ep.gripper = ep.gripper[:-1]
    with pytest.raises(DatasetError, match="gripper"):
        write_episode(tmp_path, 0, ep)
    ep = make_episode()
    ep.frames["wrist"] = ep.frames["wrist"].astype(np.float32)
    with pytest.raises(DatasetError, match=r"frames\[wrist\].*uint8"):
        write_episode(tmp_path, 0, ep)
    assert DatasetStore(tmp_path).episode_paths() == []


def test_listing_ignores_leftover_tmp(tmp_path: Path) -> None:
    store = DatasetStore(tmp_path)
    for i in (0, 1, 3):
        store.write_episode(i, make_episode(seed=i))
    leftover = store.episodes_dir / "episode_000002.h5.tmp"
    leftover.write_bytes(b"half an hdf5 file")
    (store.episodes_dir / "notes.txt").write_text("not an episode")
    assert [p.name for p in store.episode_paths()] == [
        "episode_000000.h5", "episode_000001.h5", "episode_000003.h5"]
    assert store.existing_indices() == [0, 1, 3]
    assert store.next_index() == 4
    assert store.clean_partial() == [leftover]
    assert not leftover.exists() and store.existing_indices() == [0, 1, 3]


def test_failed_write_leaves_no_final_file_and_keeps_others(tmp_path: Path, monkeypatch) -> None:
    store = DatasetStore(tmp_path)
    good = make_episode(seed=1)
    store.write_episode(0, good)
    before = store.episode_path(0).read_bytes()

    real_create = store_mod._create
    calls = {"n": 0}

    def failing_create(group, name, data, chunks=True):
        calls["n"] += 1
        if calls["n"] > 3:  # fail after some datasets are already in the temp file
            raise OSError("disk full (simulated)")
        real_create(group, name, data, chunks)

    monkeypatch.setattr(store_mod, "_create", failing_create)
    with pytest.raises(OSError, match="simulated"):
        store.write_episode(1, make_episode(seed=2))
    calls["n"] = 0
    with pytest.raises(OSError, match="simulated"):
        store.write_episode(0, make_episode(seed=3))  # overwrite attempt must not clobber index 0

    assert store.existing_indices() == [0]
    assert not store.episode_path(1).exists()
    assert store.partial_paths() == []
    assert store.episode_path(0).read_bytes() == before
    assert_episodes_equal(good, store.read_episode(0))


def test_failed_rename_leaves_no_final_file(tmp_path: Path, monkeypatch) -> None:
    def boom(src, dst):
        raise OSError("killed before rename (simulated)")

    monkeypatch.setattr(store_mod.os, "replace", boom)
    with pytest.raises(OSError, match="simulated"):
        write_episode(tmp_path, 0, make_episode())
    assert list((tmp_path / "episodes").iterdir()) == []


def test_truncated_file_is_reported_by_name(tmp_path: Path) -> None:
    store = DatasetStore(tmp_path)
    for i in range(3):
        store.write_episode(i, make_episode(seed=i))
    store.write_manifest({"task": "pick_remembered", "preset": "tiny"})
    assert [p for p in validate_dataset(tmp_path) if p.severity == "error"] == []

    bad = store.episode_path(1)
    data = bad.read_bytes()
    bad.write_bytes(data[: len(data) // 2])

    problems = validate_dataset(tmp_path)
    assert [p.path for p in problems] == [bad]
    assert str(bad) in format_problems(problems)
    with pytest.raises(DatasetError) as info:
        open_episode(bad)
    assert str(bad) in str(info.value)
    # the summary skips the broken file instead of crashing
    summary = dataset_summary(tmp_path)
    assert summary["episodes"] == 2 and summary["bad_files"] == [str(bad)]


def test_garbage_and_missing_dataset_errors(tmp_path: Path) -> None:
    junk = tmp_path / "episodes" / "episode_000000.h5"
    junk.parent.mkdir()
    junk.write_bytes(b"definitely not hdf5" * 10)
    with pytest.raises(DatasetError, match="episode_000000.h5.*HDF5"):
        open_episode(junk)

    path = write_episode(tmp_path, 1, make_episode())
    with h5py.File(path, "a") as f:
        del f["gripper"]
    with pytest.raises(DatasetError, match=r"episode_000001\.h5.*missing dataset.*gripper"):
        open_episode(path)
    with pytest.raises(DatasetError, match="does not exist"):
        open_episode(tmp_path / "nope.h5")

    issues = {p.path.name: p.issue for p in validate_dataset(tmp_path)}
    assert "HDF5" in issues["episode_000000.h5"]
    assert "gripper" in issues["episode_000001.h5"]


def test_validate_reports_shape_mismatch_and_gaps(tmp_path: Path) -> None:
    store = DatasetStore(tmp_path)
    store.write_episode(0, make_episode())
    path = store.write_episode(2, make_episode())
    with h5py.File(path, "a") as f:
        del f["cue_visible"]
        f.create_dataset("cue_visible", data=np.zeros(5, bool))
    problems = validate_dataset(tmp_path)
    issues = [(p.path, p.issue) for p in problems if p.severity == "error"]
    assert (path, "episode field 'cue_visible' has shape (5,), expected (3,)") in issues
    assert any(p == store.episodes_dir and "missing episode indices: 1" in i for p, i in issues)


def test_manifest_and_compatibility(tmp_path: Path) -> None:
    store = DatasetStore(tmp_path)
    assert store.read_manifest() == {}
    store.check_compatible("pick_remembered", "tiny")  # empty directory: anything goes
    manifest = {"task": "pick_remembered", "preset": "tiny", "seed": 0,
                "cameras": CAMERAS, "image_size": (16, 16)}
    store.write_manifest(manifest)
    assert not (tmp_path / "dataset.json.tmp").exists()
    got = store.read_manifest()
    assert got["format_version"] == 1 and got["image_size"] == [16, 16]

    store.check_compatible("pick_remembered", "tiny", cameras=tuple(CAMERAS), image_size=(16, 16))
    with pytest.raises(DatasetError) as info:
        store.check_compatible("stack_hidden", "tiny")
    msg = str(info.value)
    assert str(tmp_path) in msg and "task" in msg and "stack_hidden" in msg and "pick_remembered" in msg
    with pytest.raises(DatasetError, match="preset"):
        store.check_compatible("pick_remembered", "full")
    with pytest.raises(DatasetError, match="image_size"):
        store.check_compatible("pick_remembered", "tiny", image_size=(32, 32))

    (tmp_path / "dataset.json").write_text("{not json")
    with pytest.raises(DatasetError, match="dataset.json"):
        store.read_manifest()


def test_compatibility_without_manifest_uses_episodes(tmp_path: Path) -> None:
    write_episode(tmp_path, 0, make_episode(task="pick_remembered"))
    with pytest.raises(DatasetError, match="task.*episode_000000.h5"):
        DatasetStore(tmp_path).check_compatible("other_task", "tiny")


def test_summary_numbers(tmp_path: Path) -> None:
    store = DatasetStore(tmp_path)
    specs = [(20, True, False), (10, False, False), (30, True, False), (15, True, True), (25, False, True)]
    for i, (T, success, reactive) in enumerate(specs):
        store.write_episode(i, make_episode(seed=i, T=T, F=4, success=success, reactive=reactive))
    store.write_manifest({"task": "pick_remembered", "preset": "tiny"})
    s = dataset_summary(tmp_path)
    assert s["episodes"] == 5
    assert s["total_steps"] == 100 and s["total_frames"] == 20
    assert s["mean_episode_length"] == 20.0
    assert (s["min_episode_length"], s["max_episode_length"]) == (10, 30)
    assert s["expert_episodes"] == 3 and s["expert_success_rate"] == pytest.approx(2 / 3)
    assert s["reactive_episodes"] == 2 and s["reactive_success_rate"] == 0.5
    assert s["image_shapes"] == {"agentview": [16, 16, 3], "wrist": [16, 16, 3]}
    on_disk = sum(p.stat().st_size for p in store.episode_paths()) + store.manifest_path.stat().st_size
    assert s["bytes_on_disk"] == on_disk
    assert (s["task"], s["preset"]) == ("pick_remembered", "tiny")
    text = format_summary(s)
    assert "66.7%" in text and "50.0%" in text and "16x16x3" in text
    json.dumps(s)  # serialisable, e.g. for --json output


def test_summary_reactive_rate_from_manifest(tmp_path: Path) -> None:
    store = DatasetStore(tmp_path)
    store.write_episode(0, make_episode())
    store.write_manifest({"task": "pick_remembered", "preset": "tiny", "reactive_success_rate": 0.25})
    s = dataset_summary(tmp_path)
    assert s["reactive_success_rate"] == 0.25 and s["reactive_success_source"] == "manifest"
    assert "25.0%" in format_summary(s)


def test_empty_directory_summary_and_validation(tmp_path: Path) -> None:
    s = dataset_summary(tmp_path)
    assert s["episodes"] == 0 and s["expert_success_rate"] is None
    format_summary(s)
    assert validate_dataset(tmp_path / "missing")[0].issue == "dataset directory does not exist"


def _count_video_frames(path: Path) -> tuple[int, tuple[int, ...]]:
    import imageio.v2 as imageio

    reader = imageio.get_reader(path, format="FFMPEG")
    try:
        frames = [f for f in reader]
    finally:
        reader.close()
    return len(frames), frames[0].shape


def test_video_from_episode_and_reader(tmp_path: Path) -> None:
    ep = make_episode(F=5)
    out = write_episode_video(ep, tmp_path / "videos" / "ep0.mp4", fps=10)
    assert out.stat().st_size > 0
    n, shape = _count_video_frames(out)
    assert n == 5
    assert shape == (128, 256, 3)  # 2 cameras x 16 px, upscaled x8 to reach 256 wide
    assert [p.name for p in out.parent.iterdir()] == ["ep0.mp4"]  # no temp file left

    path = write_episode(tmp_path / "ds", 0, ep)
    with open_episode(path) as reader:
        out2 = write_episode_video(reader, tmp_path / "videos" / "ep0_reader.mp4")
    assert _count_video_frames(out2)[0] == 5


def test_video_sizes_are_even() -> None:
    from halo_policy.data.video import iter_video_frames

    ep = make_episode(H=15, W=21)
    frame = next(iter_video_frames(ep))
    assert frame.shape[1] >= 256 and frame.shape[0] % 2 == 0 and frame.shape[1] % 2 == 0


def test_data_package_import_is_light() -> None:
    code = ("import sys, halo_policy.data; "
            "heavy = [m for m in ('torch', 'mujoco', 'imageio', 'gymnasium') if m in sys.modules]; "
            "print(','.join(heavy))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True,
                         cwd=Path(__file__).resolve().parents[1])
    assert out.stdout.strip() == ""


def test_corrupted_chunk_found_by_deep_check(tmp_path: Path) -> None:
    path = write_episode(tmp_path, 0, make_episode(H=32, W=32))
    with h5py.File(path) as f:
        offset = f["frames/agentview"].id.get_chunk_info(1).byte_offset
    data = bytearray(path.read_bytes())
    data[offset + 8 : offset + 200] = bytes(b ^ 0xFF for b in data[offset + 8 : offset + 200])
    path.write_bytes(bytes(data))
    assert not [p for p in validate_dataset(tmp_path) if p.severity == "error"]  # structure is intact
    deep = [p for p in validate_dataset(tmp_path, check_data=True) if p.severity == "error"]
    assert [p.path for p in deep] == [path] and "frames/agentview" in deep[0].issue
    with open_episode(path) as reader, pytest.raises(DatasetError, match="frames/agentview"):
        reader.load()



def test_a_nan_action_is_found_by_the_deep_check_as_training_would_refuse_it(tmp_path: Path) -> None:
    ep = make_episode()
    ep.actions[3, 1] = np.nan
    path = write_episode(tmp_path, 0, ep)
    assert not [p for p in validate_dataset(tmp_path) if p.severity == "error"]  # shapes are fine
    deep = [p for p in validate_dataset(tmp_path, check_data=True) if p.severity == "error"]
    assert [(p.path, p.issue) for p in deep] == [(path, "actions holds NaN or infinite values")]

def test_datasets_made_with_a_removed_v0_task_are_refused_naming_the_v1_id(tmp_path: Path) -> None:
    path = write_episode(tmp_path / "ep", 0, make_episode(task="StoreNObjects-v0"))
    with pytest.raises(DatasetError, match=r"StoreNObjects-v0.*suite v0.*StoreNObjects-v1") as e:
        open_episode(path)
    assert str(path) in str(e.value)
    store = DatasetStore(tmp_path / "manifest")
    store.write_manifest({"task": "HeatStove-v0", "preset": "quick"})
    with pytest.raises(DatasetError, match=r"HeatStove-v0.*HeatStove-v1"):
        store.read_manifest()
    assert path.is_file() and store.manifest_path.is_file()  # refused, not removed


@pytest.mark.parametrize("camera", ["a/../../x", "/abs", "..", "wrist cam"])
def test_names_that_would_become_paths_are_refused_on_write_read_validate_and_export(tmp_path: Path, camera,
                                                                                   capsys) -> None:
    ep = make_episode()
    ep.cameras[1] = camera
    ep.frames[camera] = ep.frames.pop("wrist")
    with pytest.raises(DatasetError, match="camera .* is not a safe name"):
        write_episode(tmp_path / "d", 0, ep)
    assert DatasetStore(tmp_path / "d").episode_paths() == []
    # a received file whose attribute was edited after writing: every reader refuses it, naming the file
    path = write_episode(tmp_path / "r", 0, make_episode())
    with h5py.File(path, "r+") as f:
        f.attrs["cameras"] = np.array(["agentview", camera], dtype=h5py.string_dtype())
    with pytest.raises(DatasetError, match=f"{path.name}.*camera .* is not a safe name"):
        DatasetStore(tmp_path / "r").open_episode(0)
    from halo_policy.cli import main

    for argv in (["data", "validate", "--deep", str(tmp_path / "r")],
                 ["data", "export", str(tmp_path / "r"), "--to", "lerobot", "--out", str(tmp_path / "x" / "out")]):
        try:
            code = main(argv)
        except SystemExit as exc:
            code = exc.code
        out = capsys.readouterr()
        assert code != 0 and "is not a safe name" in out.out + out.err
    assert sorted(p.name for p in tmp_path.iterdir()) == ["r"]  # nothing written beside or outside
