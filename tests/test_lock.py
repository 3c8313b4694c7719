"""One writer per output directory (data/lock.py): a second process on a held directory gets one line
naming the holder and writes nothing; a killed holder's lock is taken over."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from halo_policy.cli import main
from halo_policy.data.lock import HOLDER, DirectoryBusy, locked

HOLD = """
import sys, time
from halo_policy.data.lock import locked
with locked(sys.argv[1], "halo collect"):
    print("held", flush=True)
    time.sleep(float(sys.argv[2]))
"""


def _holder(directory: Path, seconds: float = 600) -> subprocess.Popen:
    proc = subprocess.Popen([sys.executable, "-c", HOLD, str(directory), str(seconds)], stdout=subprocess.PIPE,
                            text=True)
    assert proc.stdout.readline().strip() == "held"
    return proc


def test_a_second_writer_is_refused_naming_the_holder_and_a_killed_holders_lock_is_taken_over(tmp_path, capsys):
    out = tmp_path / "data"
    proc = _holder(out)
    try:
        with pytest.raises(DirectoryBusy, match=rf"{out} is in use by pid {proc.pid} \(halo collect\)"):
            with locked(out, "halo train"):
                pass
        # a real command on the held directory: one line, exit 2, nothing written into it
        code = main(["collect", "--task", "RetrieveObject-v1", "--episodes", "1", "--out", str(out), "--no-progress"])
        err = capsys.readouterr().err
        assert code == 2 and err.count("\n") == 1 and f"in use by pid {proc.pid}" in err
        assert sorted(p.name for p in out.iterdir()) == [HOLDER]
    finally:
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait()
    # kill -9 leaves the holder's note behind, but the kernel has dropped the lock: the next one takes it
    assert (out / HOLDER).exists()
    with locked(out, "halo train"):
        assert f"pid {os.getpid()} (halo train)" in (out / HOLDER).read_text()
    assert list(out.iterdir()) == []


def test_a_lock_leaves_no_folder_where_nothing_was_written(tmp_path):
    with locked(tmp_path / "new", "halo train"):
        assert (tmp_path / "new").is_dir()
    assert not (tmp_path / "new").exists()
    with locked(tmp_path / "kept", "halo train"):
        (tmp_path / "kept" / "config.json").write_text("{}")
    assert [p.name for p in (tmp_path / "kept").iterdir()] == ["config.json"]


@pytest.mark.parametrize("argv", [["collect", "--task", "RetrieveObject-v1", "--episodes", "1", "--no-progress"],
                                  ["data", "import", "--from", "lerobot", "SRC"]])
def test_out_at_an_existing_file_is_one_line_and_the_file_is_kept(tmp_path, capsys, argv):
    file = tmp_path / "notes.txt"
    file.write_text("mine")
    argv = [str(tmp_path) if a == "SRC" else a for a in argv] + ["--out", str(file)]
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and f"{file} is a file, not a directory" in err and file.read_text() == "mine"


def test_within_waiting_a_held_directory_is_waited_for(tmp_path, capsys):
    from halo_policy.data.lock import waiting

    out = tmp_path / "data"
    proc = _holder(out, seconds=1.0)
    t0 = time.perf_counter()
    with waiting(), locked(out, "halo bench"):  # bench shards sharing a task's data
        assert time.perf_counter() - t0 > 0.5  # it waited for the holder to let go
        assert f"pid {os.getpid()} (halo bench)" in (out / HOLDER).read_text()
    proc.wait()
    assert f"waiting for {out}, in use by pid {proc.pid}" in capsys.readouterr().err


def test_every_writing_command_refuses_a_held_directory_before_any_work(tmp_path, capsys):
    from halo_policy.bench import BenchSpec, run_bench
    from halo_policy.data.collect import CollectionSpec, collect
    from halo_policy.data.feature_cache import encode_dataset
    from halo_policy.data.importers import ImportSpec, run_import
    from halo_policy.pipeline import JobSpec, run_job
    from halo_policy.train.loop import TrainSpec, train
    from halo_policy.vqa import VQASpec, generate_vqa

    held = tmp_path / "held"
    proc = _holder(held)
    try:
        calls = {
            "collect": lambda: collect(CollectionSpec("RetrieveObject-v1", "quick", 1, held), progress=False),
            "data import": lambda: run_import(ImportSpec("lerobot", tmp_path, held, progress=False)),
            "vqa": lambda: generate_vqa(VQASpec(data=tmp_path, out=held / "q.jsonl.gz")),
            "encode": lambda: encode_dataset(held, backbone=None),
            "train": lambda: train(TrainSpec(data=tmp_path, out=held)),
            "bench": lambda: run_bench(BenchSpec(out=held), say=lambda s: None),
            "run": lambda: run_job(JobSpec(out=held), say=lambda s: None),
        }
        for name, call in calls.items():
            with pytest.raises(DirectoryBusy, match=f"in use by pid {proc.pid}"):
                call()
        run = tmp_path / "run"
        run.mkdir()
        assert main(["eval", "--run", str(run), "--episodes", "1", "--out", str(held / "eval.json")]) == 2
        assert f"in use by pid {proc.pid}" in capsys.readouterr().err
        assert sorted(p.name for p in held.iterdir()) == [HOLDER]  # nothing written into it
    finally:
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait()
