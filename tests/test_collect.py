"""`halo collect`, `halo data info/validate`: resume, summaries, and clear errors on bad input."""

from __future__ import annotations

import json

import pytest

from halo_policy import recipe
from halo_policy.cli import main
from halo_policy.data import DatasetStore
from halo_policy.data.collect import CollectionSpec, collect

TASK = "RetrieveObject-v1"


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    out = tmp_path_factory.mktemp("ds")
    summary = collect(CollectionSpec(TASK, "quick", episodes=3, out=out, seed=5), progress=False)
    return out, summary


def test_collect_writes_episodes_and_rates(dataset):
    out, summary = dataset
    store = DatasetStore(out)
    assert store.existing_indices() == [0, 1, 2]
    manifest = store.read_manifest()
    assert manifest["task"] == TASK and manifest["preset"] == "quick"
    assert (manifest["frame_every"], manifest["corrections"]) == (recipe.FRAME_EVERY, recipe.CORRECTIONS)  # the recipe
    for key in ("expert_success_rate", "reactive_success_rate"):
        assert 0.0 <= manifest[key] <= 1.0 and manifest[key] == summary[key]
    with store.open_episode(1) as ep:
        assert ep.seed == 6  # episode i uses seed + i
        assert ep.frames("agentview").shape[1:] == (64, 64, 3)


def test_rerun_resumes_only_missing_episodes(dataset, tmp_path):
    out, _ = dataset
    store = DatasetStore(out)
    before = store.episode_path(0).stat().st_mtime_ns
    store.episode_path(2).unlink()  # as if killed while writing episode 2
    (store.episodes_dir / "episode_000002.h5.tmp").write_bytes(b"half an episode")
    summary = collect(CollectionSpec(TASK, "quick", episodes=3, out=out, seed=5), progress=False)
    assert summary["collected_now"] == 1 and summary["resumed_from"] == 2
    assert store.existing_indices() == [0, 1, 2] and not store.partial_paths()
    assert store.episode_path(0).stat().st_mtime_ns == before  # untouched


def test_other_task_in_directory_is_refused(dataset, capsys):
    out, _ = dataset
    names = sorted(p.name for p in DatasetStore(out).episode_paths())
    rc = main(["collect", "--task", "HeatStove-v1", "--episodes", "1", "--out", str(out), "--no-progress"])
    assert rc == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "task" in err and TASK in err
    assert sorted(p.name for p in DatasetStore(out).episode_paths()) == names


@pytest.mark.parametrize("argv, needle", [
    (["collect", "--task", "NoSuch-v0", "--episodes", "1", "--out", "x"], "NoSuch-v0"),
    (["collect", "--task", TASK, "--episodes", "0", "--out", "x"], "--episodes"),
    (["collect", "--task", TASK, "--episodes", "1", "--out", "x", "--frame-every", "3"], "divide the memory stride"),
    (["data", "info", "/nonexistent/dataset"], "/nonexistent/dataset"),
])
def test_bad_input_gives_one_clear_line(argv, needle, capsys, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    assert main(argv) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and needle in err


def test_unknown_preset_is_refused(capsys):
    with pytest.raises(SystemExit):
        main(["collect", "--task", TASK, "--episodes", "1", "--out", "x", "--preset", "huge"])
    assert "huge" in capsys.readouterr().err


def test_info_json_and_validate_reports_corrupt_file(dataset, tmp_path, capsys):
    out, _ = dataset
    copy = tmp_path / "copy"
    import shutil

    shutil.copytree(out, copy)
    assert main(["data", "info", str(copy), "--json", str(tmp_path / "info.json")]) == 0
    info = json.loads((tmp_path / "info.json").read_text())
    assert info["episodes"] == 3
    assert main(["data", "validate", str(copy)]) == 0
    bad = DatasetStore(copy).episode_path(1)
    bad.write_bytes(bad.read_bytes()[: bad.stat().st_size // 2])
    capsys.readouterr()
    with pytest.raises(SystemExit) as exc:
        main(["data", "validate", str(copy)])
    assert exc.value.code == 1
    assert bad.name in capsys.readouterr().out


def test_video_plays_in_real_time(tmp_path):
    import imageio.v2 as imageio

    collect(CollectionSpec(TASK, "quick", episodes=1, out=tmp_path, video=True), progress=False)
    video = tmp_path / "videos" / "episode_000000.mp4"
    reader = imageio.get_reader(video)
    assert reader.get_meta_data()["fps"] == pytest.approx(10 / recipe.FRAME_EVERY, rel=0.05)  # the recipe's frames
    with DatasetStore(tmp_path).open_episode(0) as ep:
        assert reader.count_frames() == ep.num_frames


def test_two_workers_give_the_same_episodes(dataset, tmp_path):
    out, _ = dataset
    collect(CollectionSpec(TASK, "quick", episodes=2, out=tmp_path, seed=5, workers=2), progress=False)
    import numpy as np

    for i in range(2):
        a, b = DatasetStore(out).read_episode(i), DatasetStore(tmp_path).read_episode(i)
        np.testing.assert_array_equal(a.actions, b.actions)
        np.testing.assert_array_equal(a.frames["wrist"], b.frames["wrist"])


def test_resume_over_a_corrupted_episode_names_it(dataset, tmp_path, capsys):
    import shutil

    copy = tmp_path / "copy"
    shutil.copytree(dataset[0], copy)
    bad = DatasetStore(copy).episode_path(0)
    bad.write_bytes(b"\x89HDF\r\n" + b"\0" * 100)
    rc = main(["collect", "--task", TASK, "--episodes", "3", "--seed", "5", "--out", str(copy), "--no-progress"])
    assert rc == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and bad.name in err
    assert DatasetStore(copy).existing_indices() == [0, 1, 2]  # nothing removed


def test_spurious_split_is_measured_and_kept_apart(tmp_path, capsys):
    """HeatStove's cue (the stove goes on after the shortest delay) needs the expert to act: the
    agreement is measured from the stored events. A directory of one split refuses the other."""
    out = tmp_path / "heat"
    summary = collect(CollectionSpec("HeatStove-v1", "quick", episodes=3, out=out, spurious=1.0), progress=False)
    assert summary["spurious_agreement"] == 1.0 and summary["expert_success_rate"] == 1.0
    assert DatasetStore(out).read_manifest()["spurious"] == 1.0
    clean = collect(CollectionSpec("HeatStove-v1", "quick", episodes=3, out=tmp_path / "clean", seed=40),
                    progress=False)
    assert "spurious_agreement" not in clean
    from halo_policy.data.collect import spurious_agreement_rate

    assert spurious_agreement_rate(tmp_path / "clean") < 1.0  # delays drawn from the whole range
    assert main(["collect", "--task", "HeatStove-v1", "--episodes", "3", "--out", str(out)]) == 2
    assert "spurious" in capsys.readouterr().err


def test_corrective_demonstrations_miss_first_and_still_succeed(monkeypatch):
    """--corrections: each grasp first heads for a point off the block, then over it, and each
    release for a point off its target, then over it. The waypoints of the clean demonstration of
    the same seed are all centred; the corrected one has one off per grasp and per release (the
    states it teaches recovering from), and it still succeeds."""
    import numpy as np

    from halo_policy.envs.experts import CLOSED, ScriptedExpert
    from halo_policy.data.rollout import record_expert_episode

    original, targets = ScriptedExpert.move_to, []

    def logged(self, target, *args, **kwargs):
        targets.append((np.asarray(target, float).copy(), self.env.body_pos("block").copy(), self.grip))
        return original(self, target, *args, **kwargs)

    monkeypatch.setattr(ScriptedExpert, "move_to", logged)

    def misses():  # (grasps: open-hand waypoints below carrying height off the block in x or y,
        # releases: holding waypoints off the next, lower one: the target they re-centre on)
        grasp = [np.abs(t[:2] - b[:2]).max() for t, b, g in targets if g != CLOSED and 0.142 < t[2] < 0.16]
        release = [np.abs(t[:2] - nxt[:2]).max() for (t, _, g), (nxt, _, _) in zip(targets, targets[1:])
                   if g == CLOSED and nxt[2] < t[2]]
        targets.clear()
        return [o for o in grasp if o > 0.001], [o for o in release if o > 0.001]

    clean = record_expert_episode("ReturnToContainer-v1", 4, frame_every=8)
    clean_grasp, clean_release = misses()
    corrected = record_expert_episode("ReturnToContainer-v1", 4, frame_every=8, corrections=0.04)
    corrected_grasp, corrected_release = misses()
    assert clean.success and corrected.success
    assert clean_grasp == [] and len(corrected_grasp) == 2 and max(corrected_grasp) <= 0.04
    # the drop in the sink and the one on the plate
    assert clean_release == [] and len(corrected_release) == 2 and max(corrected_release) <= 0.04
    assert corrected.meta["corrections"] == 0.04 and "corrections" not in clean.meta
    with pytest.raises(ValueError, match="--corrections must be in"):
        CollectionSpec("ReturnToContainer-v1", "quick", episodes=1, out="x", corrections=0.5)


def test_a_full_disk_is_one_line_keeps_the_finished_episodes_and_the_rerun_resumes(tmp_path, capsys, monkeypatch):
    import errno

    from halo_policy.data import store as store_mod

    real, calls = store_mod._write_contents, []

    def fills_the_disk(f, episode):  # the second episode's write finds the device full
        calls.append(1)
        if len(calls) == 2:
            raise OSError(errno.ENOSPC, "No space left on device", f.filename)
        real(f, episode)

    monkeypatch.setattr(store_mod, "_write_contents", fills_the_disk)
    out = tmp_path / "d"
    argv = ["collect", "--task", "RetrieveObject-v1", "--episodes", "2", "--out", str(out), "--workers", "1",
            "--frame-every", "8", "--no-progress"]
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "no space left on the device writing" in err and "resumes" in err
    assert [p.name for p in DatasetStore(out).episode_paths()] == ["episode_000000.h5"]
    monkeypatch.setattr(store_mod, "_write_contents", real)
    assert main(argv) == 0
    assert len(DatasetStore(out).episode_paths()) == 2


def test_a_reader_that_leaves_early_gets_no_traceback(dataset):  # dataset: (directory, summary)
    """`halo data info DIR | head -c 10`: the pipe closes before the table is written."""
    import subprocess
    import sys

    proc = subprocess.Popen([sys.executable, "-m", "halo_policy.cli", "data", "info", str(dataset[0])],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    proc.stdout.close()  # the reader is gone before the command prints
    err = proc.stderr.read().decode()
    assert proc.wait() == 141 and "Traceback" not in err and "BrokenPipe" not in err, err
