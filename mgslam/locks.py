"""Lock files between processes: an ``flock`` on a file holding the owner's pid.

The kernel drops the lock when its process dies, so a lock left by a killed process is free
again (taken over by the next one); the file is removed when the lock is released.
"""

from __future__ import annotations

import contextlib
import fcntl
import os
from collections.abc import Iterator
from pathlib import Path


class LockHeld(Exception):
    """The lock is held by another process (``owner``: its pid as written, or '?')."""

    def __init__(self, path: Path, owner: str):
        super().__init__(f"{path} is held by pid {owner}")
        self.path = path
        self.owner = owner


class FileLock:
    """An exclusive lock on ``path`` (created where missing)."""

    def __init__(self, path: str | Path):
        self.path = Path(path)
        self._fd: int | None = None

    def acquire(self, wait: bool = False) -> None:
        """Take the lock; LockHeld where another process holds it and ``wait`` is False."""
        while True:
            fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o644)
            try:
                fcntl.flock(fd, fcntl.LOCK_EX if wait else fcntl.LOCK_EX | fcntl.LOCK_NB)
            except BlockingIOError:
                owner = os.pread(fd, 32, 0).decode(errors="replace").strip() or "?"
                os.close(fd)
                raise LockHeld(self.path, owner) from None
            except BaseException:
                os.close(fd)
                raise
            try:  # the previous holder may have removed the file before we locked it
                same = os.fstat(fd).st_ino == os.stat(self.path).st_ino
            except FileNotFoundError:
                same = False
            if same:
                break
            os.close(fd)
        os.ftruncate(fd, 0)
        os.pwrite(fd, f"{os.getpid()}\n".encode(), 0)
        self._fd = fd

    def release(self) -> None:
        """Remove the file and drop the lock (nothing where it is not held)."""
        if self._fd is None:
            return
        with contextlib.suppress(FileNotFoundError):
            os.unlink(self.path)
        os.close(self._fd)
        self._fd = None


@contextlib.contextmanager
def file_lock(path: str | Path, wait: bool = True) -> Iterator[FileLock]:
    """``FileLock(path)`` held for the block."""
    lock = FileLock(path)
    lock.acquire(wait)
    try:
        yield lock
    finally:
        lock.release()
