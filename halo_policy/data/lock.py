"""One writer per output directory: `collect`, `import`, `vqa`, `encode`, `train`, `eval`, `bench` and
`run` hold an exclusive lock on the directory they write, so a second process on the same directory
gets one line naming the holder instead of interleaving its files with the first one's.

The lock is `flock` on the directory itself: the kernel drops it when the holder exits or is killed,
so a killed process leaves no stale lock to clear. While it is held, a small file in the directory
names the holder (pid and command) for the message; it is removed on release, and so is a
directory the lock created if nothing else was written into it.
"""

from __future__ import annotations

import contextvars
import fcntl
import functools
import os
import sys
from contextlib import contextmanager
from pathlib import Path
from typing import Callable, Iterator

HOLDER = ".halo-lock"
# set by `waiting()`: a held directory is waited for instead of refused (bench shards that share a
# task's data: the second waits while the first collects, then finds the episodes there)
_WAIT = contextvars.ContextVar("halo_lock_wait", default=False)


class DirectoryBusy(ValueError):
    """Another process holds the output directory (a ValueError: the CLI prints it as one line)."""


@contextmanager
def locked(directory: str | os.PathLike[str], command: str) -> Iterator[Path]:
    """Hold `directory` (created if missing) for `command`, or raise DirectoryBusy naming the holder.
    Under torchrun only rank 0 takes it: the other ranks write nothing of their own."""
    directory = Path(directory)
    if int(os.environ.get("RANK", "0")) > 0:
        yield directory
        return
    if directory.exists() and not directory.is_dir():
        raise ValueError(f"{directory} is a file, not a directory")
    while True:
        created, fd = _open_locked(directory)
        # the holder we waited for (or raced) may have removed its empty directory as it let go: then
        # our lock is on a deleted folder, and we start again on the one that now stands there
        try:
            if os.stat(directory).st_ino == os.fstat(fd).st_ino:
                break
        except FileNotFoundError:
            pass
        os.close(fd)
    info = directory / HOLDER
    try:
        info.write_text(f"pid {os.getpid()} ({command})\n", encoding="utf-8")
        yield directory
    finally:
        info.unlink(missing_ok=True)
        if created:
            try:
                directory.rmdir()  # only if the command wrote nothing: a refused input leaves no folder
            except OSError:
                pass
        os.close(fd)  # releases the lock


def _open_locked(directory: Path) -> tuple[bool, int]:
    """(whether we created `directory`, a descriptor of it holding its lock)."""
    created = not directory.exists()
    directory.mkdir(parents=True, exist_ok=True)
    fd = os.open(directory, os.O_RDONLY | os.O_DIRECTORY)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        try:
            holder = (directory / HOLDER).read_text(encoding="utf-8").strip()
        except OSError:
            holder = "another process"
        if not _WAIT.get():
            os.close(fd)
            raise DirectoryBusy(f"{directory} is in use by {holder}; wait for it to finish or choose another "
                                "output directory") from None
        print(f"waiting for {directory}, in use by {holder}", file=sys.stderr, flush=True)
        fcntl.flock(fd, fcntl.LOCK_EX)
    return created, fd


@contextmanager
def waiting() -> Iterator[None]:
    """Within it, `locked` waits for a held directory instead of refusing it."""
    token = _WAIT.set(True)
    try:
        yield
    finally:
        _WAIT.reset(token)


def holds(where: Callable[..., str | os.PathLike[str] | None], command: str):
    """Decorator: the function runs holding `where(*args, **kwargs)`, its output directory (None: a call
    that writes nothing, e.g. `halo bench --tables-only` while the bench runs)."""
    def wrap(fn):
        @functools.wraps(fn)
        def inner(*args, **kwargs):
            directory = where(*args, **kwargs)
            if directory is None:
                return fn(*args, **kwargs)
            with locked(directory, command):
                return fn(*args, **kwargs)
        return inner
    return wrap
