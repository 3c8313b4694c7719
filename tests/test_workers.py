"""Pool workers end with their parent, even when it is killed by a signal it cannot handle."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time

import pytest

from halo_policy.workers import process_pool

PARENT = """
import os, sys, time
from halo_policy.workers import process_pool
pool = process_pool(1, start=sys.argv[1])
print(pool.submit(os.getpid).result(), flush=True)
pool.submit(time.sleep, 120)
time.sleep(120)
"""


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    # a zombie (killed, not yet reaped by init) counts as gone
    with open(f"/proc/{pid}/stat") as f:
        return f.read().split(")")[-1].split()[0] != "Z"


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="PR_SET_PDEATHSIG is Linux's")
@pytest.mark.parametrize("start", ["spawn", "fork"])
def test_workers_die_with_a_killed_parent(start):
    parent = subprocess.Popen([sys.executable, "-c", PARENT, start], stdout=subprocess.PIPE, text=True)
    try:
        worker = int(parent.stdout.readline())
        assert worker != parent.pid and _alive(worker)
        parent.send_signal(signal.SIGKILL)
        parent.wait(10)
        deadline = time.monotonic() + 10
        while _alive(worker) and time.monotonic() < deadline:
            time.sleep(0.05)
        assert not _alive(worker), "the pool's worker outlived its killed parent"
    finally:
        parent.kill()


def test_pool_runs_the_initializer_and_jobs(tmp_path):
    with process_pool(2, initializer=os.chdir, initargs=(str(tmp_path),)) as pool:
        assert {pool.submit(os.getcwd).result() for _ in range(3)} == {str(tmp_path)}
        assert list(pool.map(abs, [-1, 2, -3])) == [1, 2, 3]


def _sleep_then_mark(directory: str, i: int) -> int:
    time.sleep(0.5)
    open(os.path.join(directory, f"job{i}"), "w").close()
    return i


def test_an_interrupt_in_the_parent_drops_the_queued_jobs_and_stops_the_running_ones(tmp_path):
    """Ctrl-C during `halo collect --workers 2` once let the pool finish every queued episode."""
    import concurrent.futures as cf

    with pytest.raises(KeyboardInterrupt):
        with process_pool(2, start="fork") as pool:
            futures = [pool.submit(_sleep_then_mark, str(tmp_path), i) for i in range(20)]
            next(cf.as_completed(futures))
            raise KeyboardInterrupt
    time.sleep(1.5)  # what a surviving worker would have written by now
    done = len(list(tmp_path.iterdir()))
    assert 1 <= done <= 4, f"{done} of 20 jobs ran after the interrupt"
    assert all(f.cancelled() or f.done() for f in futures)
