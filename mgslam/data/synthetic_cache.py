"""The cache of rendered synthetic sequences (the built-in one of ``mgslam run`` among them).

A sequence is rendered once into ``<cache>/synthetic/<name>`` and reused while it is whole. Two
processes asking for the same sequence at once do not clobber each other: rendering holds a lock
beside the folder (``mgslam.locks``) and writes into a temporary folder of its own
(``render_sequence``); the second waits, then uses the finished one.
"""

from __future__ import annotations

import json
import os
import sys
from pathlib import Path
from typing import Any

from mgslam.data.synthetic import DEFAULT_NAME, GENERATOR_VERSION, SEQUENCE_FILES, render_sequence
from mgslam.errors import MgslamError
from mgslam.locks import FileLock, LockHeld


def sequence_complete(folder: str | Path, expected: dict[str, Any] | None = None) -> bool:
    """Whether ``folder`` holds a whole synthetic sequence (whose parameters match ``expected``)."""
    folder = Path(folder)
    if not all((folder / name).is_file() for name in SEQUENCE_FILES):
        return False
    try:
        info = json.loads((folder / "synthetic.json").read_text())
    except (OSError, ValueError):
        return False
    if not isinstance(info, dict) or info.get("version") != GENERATOR_VERSION:
        return False
    if any(info.get(key) != value for key, value in (expected or {}).items()):
        return False
    for listing in ("rgb.txt", "depth.txt"):
        try:
            lines = (folder / listing).read_text().splitlines()
        except OSError:
            return False
        names = [line.split()[1] for line in lines if line.strip() and not line.startswith("#")]
        if len(names) != info.get("frames"):
            return False
        for name in names:
            file = folder / name
            if not file.is_file() or file.stat().st_size == 0:
                return False
    return True


def cached_sequence(
    folder: str | Path,
    path: str = "loop",
    frames: int = 400,
    rate: float = 15.0,
    seed: int = 0,
    width: int = 640,
    height: int = 480,
    progress: bool = True,
) -> Path:
    """``folder`` if it already holds this sequence complete, else render it there.

    Rendering holds ``.<name>.lock`` beside the folder (``mgslam.locks``): a second process
    asking for the same sequence meanwhile waits, then uses the finished one.
    """
    folder = Path(folder)
    expected = {"path": path, "frames_requested": frames, "rate": float(rate), "seed": seed}
    expected |= {"width": width, "height": height}
    if sequence_complete(folder, expected):
        return folder
    try:
        folder.parent.mkdir(parents=True, exist_ok=True)
        lock = FileLock(folder.parent / f".{folder.name}.lock")
        try:
            lock.acquire(wait=False)
        except LockHeld as held:
            print(f"note: waiting for pid {held.owner}, which renders {folder}", file=sys.stderr)
            lock.acquire(wait=True)
    except OSError as exc:
        raise MgslamError(f"cannot lock the cache: {exc.strerror or exc}", folder) from None
    try:
        if sequence_complete(folder, expected):  # another process rendered it meanwhile
            return folder
        return render_sequence(
            folder, path, frames, rate, seed, width, height, progress, overwrite=True
        )
    finally:
        lock.release()


def default_sequence_dir(cache_dir: str | Path | None = None) -> Path:
    """Where the built-in sequence lives: ``<cache>/synthetic/loop-400-15hz-s0``.

    ``<cache>`` is ``cache_dir``, else $MGSLAM_CACHE, else ``~/.cache/mgslam``.
    """
    if cache_dir is None:
        env = os.environ.get("MGSLAM_CACHE", "").strip()
        cache_dir = Path(env).expanduser() if env else Path.home() / ".cache" / "mgslam"
    return Path(cache_dir) / "synthetic" / DEFAULT_NAME


def default_sequence(cache_dir: str | Path | None = None) -> Path:
    """The built-in sequence of ``mgslam run`` without a PATH: the loop, 400 frames at 15 Hz,
    seed 0, 640x480; rendered once into the cache (again if the cached copy is incomplete)."""
    return cached_sequence(default_sequence_dir(cache_dir), "loop", 400, 15.0, 0, 640, 480)
