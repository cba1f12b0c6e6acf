"""The run folder as one unit: written beside its place, moved in whole, one writer at a time.

A run writes its outputs into a hidden staging folder beside the target (``.<name>.mgslam-*``)
and ``publish`` swaps it into place in one step (``renameat2(RENAME_EXCHANGE)`` on Linux, two
renames elsewhere), so the target holds the previous run or the new one, never a mix. Checkpoints
(a partial run: the trajectory so far and a ``summary.json`` with ``"partial": true``) are
published the same way, but only where the target holds no complete run: an ``--overwrite``
leaves the old run whole until the new one is complete.

The writer holds ``.<name>.lock`` beside the target (``mgslam.locks``: the owner's pid in it): a
second writer is refused; the lock of a dead process is free again, and that process's leftover
staging folders are removed by the next writer.
"""

from __future__ import annotations

import contextlib
import ctypes
import errno
import json
import os
import shutil
import sys
import tempfile
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

from mgslam.errors import MgslamError
from mgslam.locks import FileLock, LockHeld

RUN_MARKER = "summary.json"
_STAGING = ".mgslam-"  # infix of the hidden folders beside the target
_RENAME_EXCHANGE = 2
_AT_FDCWD = -100


def read_run_summary(folder: str | Path) -> dict[str, Any] | None:
    """A run folder's ``summary.json`` as a dict; None where it has none that reads as one."""
    try:
        summary = json.loads((Path(folder) / RUN_MARKER).read_text())
    except (OSError, ValueError):
        return None
    return summary if isinstance(summary, dict) else None


def is_partial_run(folder: str | Path) -> bool:
    """Whether ``folder`` holds a checkpoint of a run that did not finish."""
    summary = read_run_summary(folder)
    return bool(summary and summary.get("partial"))


def partial_note(folder: str | Path) -> str | None:
    """One line saying that ``folder`` holds a partial run, or one cut short by a second
    interrupt (None where it holds neither)."""
    summary = read_run_summary(folder)
    if not summary:
        return None
    frames = summary.get("frames", 0)
    if summary.get("partial"):
        return (
            f"note: {folder} holds a partial run (a checkpoint after {frames} tracked frames; "
            "the run did not finish): trajectories and summary.json only"
        )
    if summary.get("aborted"):
        return (
            f"note: {folder} holds a run cut short by a second interrupt after {frames} "
            "tracked frames: trajectories and summary.json only"
        )
    return None


def check_target(out: Path, overwrite: bool) -> None:
    """MgslamError where ``out`` may not receive a run: another run is writing it, it is not a
    folder, holds a run (complete or partial) without ``overwrite``, or holds other files (never
    replaced)."""
    lock = FileLock(_lock_path(out.absolute()))
    with contextlib.suppress(FileNotFoundError):  # no folder to lock in: nobody writes there
        try:
            lock.acquire()
        except LockHeld as held:
            raise _busy(out, held) from None
        lock.release()
    _check_contents(out, overwrite)


@contextlib.contextmanager
def editing(folder: str | Path) -> Iterator[Path]:
    """Hold ``folder``'s run lock while a command rewrites files in it (``mgslam map``);
    MgslamError where another process writes it."""
    folder = Path(folder)
    lock = FileLock(_lock_path(folder.absolute()))
    try:
        lock.acquire()
    except LockHeld as held:
        raise _busy(folder, held) from None
    except FileNotFoundError:
        raise MgslamError("no such run folder", folder) from None
    try:
        yield folder
    finally:
        lock.release()


def _check_contents(out: Path, overwrite: bool) -> None:
    """``check_target`` but the lock (which the caller holds or has checked)."""
    if out.exists() and not out.is_dir():
        raise MgslamError("output path exists and is not a folder", out)
    if not out.is_dir():
        return
    if (out / RUN_MARKER).exists():
        if not overwrite:
            what = "a partial run" if is_partial_run(out) else "a run"
            raise MgslamError(f"output folder already holds {what} (use --overwrite)", out)
        return
    if any(out.iterdir()):
        raise MgslamError(
            "output folder is not empty and holds no run (no summary.json): choose a new or "
            "empty folder",
            out,
        )


def _lock_path(target: Path) -> Path:
    return target.parent / f".{target.name}.lock"


def _busy(target: Path, held: LockHeld) -> MgslamError:
    return MgslamError(
        f"output folder is being written by another mgslam run (pid {held.owner})", target
    )


def exchange(a: Path, b: Path) -> bool:
    """Swap two folders in one step; False where the system cannot (then nothing moved)."""
    libc = ctypes.CDLL(None, use_errno=True)
    rename2 = getattr(libc, "renameat2", None)
    if rename2 is None:
        return False
    if rename2(_AT_FDCWD, os.fsencode(a), _AT_FDCWD, os.fsencode(b), _RENAME_EXCHANGE) == 0:
        return True
    code = ctypes.get_errno()
    if code in (errno.EINVAL, errno.ENOSYS, errno.ENOTSUP, errno.EOPNOTSUPP):
        return False
    raise OSError(code, os.strerror(code), str(b))


class RunFolder:
    """One run's output folder (see the module docstring); use as a context manager.

    Outputs go to ``staging``; ``checkpoint(write)`` publishes a partial run written by
    ``write(folder)`` where the target holds no complete run; ``publish()`` moves the staging
    folder into place. Leaving the block without publishing removes the staging folder.
    """

    def __init__(self, target: str | Path, overwrite: bool = True):
        self.target = Path(target).absolute()
        self.overwrite = overwrite
        self.lock = FileLock(_lock_path(self.target))
        self.staging: Path | None = None
        self.published = False

    def __enter__(self) -> RunFolder:
        parent = self.target.parent
        try:
            parent.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise MgslamError(f"cannot create output folder: {exc.strerror}", self.target) from None
        if not os.access(parent, os.W_OK):
            raise MgslamError("output folder cannot be created here (not writable)", parent)
        try:
            self.lock.acquire()
        except LockHeld as held:
            raise _busy(self.target, held) from None
        except OSError as exc:
            raise MgslamError(f"cannot lock output folder: {exc.strerror}", self.target) from None
        try:
            _check_contents(self.target, self.overwrite)
            self._remove_leftovers()
            self.staging = self._new_folder("run")
        except BaseException:
            self.lock.release()
            raise
        return self

    def __exit__(self, *exc: object) -> None:
        if self.staging is not None and not self.published:
            shutil.rmtree(self.staging, ignore_errors=True)
        self.lock.release()

    def _new_folder(self, what: str) -> Path:
        """An empty hidden folder beside the target, with the usual permissions."""
        try:
            folder = Path(
                tempfile.mkdtemp(
                    prefix=f".{self.target.name}{_STAGING}{what}-{os.getpid()}-",
                    dir=self.target.parent,
                )
            )
        except OSError as exc:
            raise MgslamError(
                f"output folder is not writable: {exc.strerror}", self.target
            ) from None
        umask = os.umask(0)
        os.umask(umask)
        os.chmod(folder, 0o777 & ~umask)
        return folder

    def _remove_leftovers(self) -> None:
        """Staging folders of earlier writers (dead: we hold the lock)."""
        for stale in self.target.parent.glob(f".{self.target.name}{_STAGING}*"):
            shutil.rmtree(stale, ignore_errors=True)

    def holds_complete_run(self) -> bool:
        """Whether the target now holds a finished run (checkpoints then stay out of it)."""
        return (self.target / RUN_MARKER).is_file() and not is_partial_run(self.target)

    def _move_in(self, folder: Path) -> None:
        """Put ``folder`` at the target in one step; the folder it replaces is removed."""
        if not self.target.exists():
            os.rename(folder, self.target)
            return
        if exchange(folder, self.target):
            shutil.rmtree(folder, ignore_errors=True)  # now the previous contents
            return
        old = self._new_folder("old")  # no exchange here: a short moment without a target
        os.rename(self.target, old / "run")
        os.rename(folder, self.target)
        shutil.rmtree(old, ignore_errors=True)

    def checkpoint(self, write: Callable[[Path], None]) -> bool:
        """Publish the partial run ``write`` puts into a fresh folder, unless the target holds a
        complete run; returns whether it was published."""
        if self.holds_complete_run():
            return False
        folder = self._new_folder("checkpoint")
        try:
            write(folder)
            self._move_in(folder)
        except BaseException:
            shutil.rmtree(folder, ignore_errors=True)
            raise
        return True

    def publish(self) -> Path:
        """Move the staging folder into place (the previous run goes); returns the target."""
        assert self.staging is not None
        _sync_folder(self.staging)
        self._move_in(self.staging)
        self.published = True
        return self.target


def _sync_folder(folder: Path) -> None:
    """fsync a folder's entries (the files themselves are synced as they are written)."""
    with contextlib.suppress(OSError):
        fd = os.open(folder, os.O_RDONLY)
        try:
            os.fsync(fd)
        finally:
            os.close(fd)


def warn_partial(folder: str | Path) -> None:
    """Print ``partial_note`` to stderr where ``folder`` holds a partial run."""
    note = partial_note(folder)
    if note:
        print(note, file=sys.stderr)
