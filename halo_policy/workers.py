"""Process pools whose workers end with the command that started them.

A pool's workers outlive a parent killed by a signal (``kill PID``): they would finish their jobs,
write their results and hold the CPU that whatever runs next needs. Here each worker asks Linux to
send it SIGTERM when its parent dies (``PR_SET_PDEATHSIG``); elsewhere pools behave as usual.
"""

from __future__ import annotations

import concurrent.futures as cf
import multiprocessing as mp
import os
import signal
import sys

PR_SET_PDEATHSIG = 1  # <sys/prctl.h>


def _die_with_parent(parent: int, initializer, initargs) -> None:
    if sys.platform.startswith("linux"):
        import ctypes

        ctypes.CDLL(None, use_errno=True).prctl(PR_SET_PDEATHSIG, signal.SIGTERM)
        if os.getppid() != parent:  # the parent died before the request was in place
            os._exit(1)
    if initializer is not None:
        initializer(*initargs)


class _Pool(cf.ProcessPoolExecutor):
    def __exit__(self, exc_type, exc, tb):
        if exc_type is None:
            return super().__exit__(exc_type, exc, tb)
        # Ctrl-C or an error in the parent: drop the queued jobs and stop the running ones, rather
        # than wait for every job (a collection went on for 26 s after Ctrl-C). Episode and checkpoint
        # writes are atomic, so a stopped job leaves at most a temporary file that the rerun removes
        workers = list((self._processes or {}).values())
        self.shutdown(wait=False, cancel_futures=True)
        for p in workers:
            p.terminate()
        for p in workers:
            p.join(timeout=5)
        return False


def process_pool(workers: int, start: str = "spawn", initializer=None, initargs: tuple = ()) -> cf.ProcessPoolExecutor:
    """A ProcessPoolExecutor of `workers` processes (`start`: the multiprocessing start method;
    spawn wherever a worker renders, since an EGL context must not be forked) that die with this
    process, and stop at once when the `with` block that holds it ends in an exception (Ctrl-C).
    Create it from the main thread: the signal follows the thread that started a worker."""
    return _Pool(workers, mp_context=mp.get_context(start), initializer=_die_with_parent,
                 initargs=(os.getpid(), initializer, initargs))
