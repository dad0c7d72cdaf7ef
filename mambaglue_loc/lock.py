"""One writer per output: an advisory `fcntl.flock` lock held while a file or folder is written.

The lock is `NAME.lock` next to the output, holding the pid of its owner. The kernel releases a
flock when its process dies, however it dies (SIGKILL included), so a lock left by a killed run
never blocks the next one; the file itself is removed on a clean release. A second writer of the
same output stops at once with `LockedError`, naming the lock and the running process, or waits
up to `timeout` seconds for it.
"""

from __future__ import annotations

import contextlib
import errno
import fcntl
import os
import time
from collections.abc import Iterator
from pathlib import Path


class LockedError(RuntimeError):
    """Another process holds the lock of an output."""


def lock_path(path: str | Path) -> Path:
    """The lock file of an output file or folder: `NAME.lock` next to it."""
    path = Path(path)
    return path.with_name(path.name + ".lock")


def _owner(lock: Path) -> str:
    try:
        pid = lock.read_text().strip()
    except OSError:
        pid = ""
    return f"process {pid}" if pid else "another process"


@contextlib.contextmanager
def locked(path: str | Path, timeout: float = 0.0) -> Iterator[Path]:
    """Hold the lock of the output `path` for the block; yields the lock file."""
    lock = lock_path(path)
    lock.parent.mkdir(parents=True, exist_ok=True)
    deadline = time.monotonic() + timeout
    while True:
        fd = os.open(lock, os.O_RDWR | os.O_CREAT, 0o644)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError as e:
            os.close(fd)
            if e.errno not in (errno.EAGAIN, errno.EACCES):
                raise
            if time.monotonic() >= deadline:
                raise LockedError(
                    f"{path} is being written by {_owner(lock)} (lock {lock}); wait for it to "
                    "finish or stop it: two runs on one output would interleave their writes"
                ) from None
            time.sleep(0.1)
            continue
        # The owner before us may have removed the file between our open and our flock.
        try:
            same = os.stat(lock).st_ino == os.fstat(fd).st_ino
        except FileNotFoundError:
            same = False
        if same:
            break
        os.close(fd)
    try:
        os.ftruncate(fd, 0)
        os.write(fd, f"{os.getpid()}\n".encode())
        yield lock
    finally:
        lock.unlink(missing_ok=True)  # while still held: a waiter then retries on a new file
        os.close(fd)
