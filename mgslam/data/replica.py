"""Replica sequences in the NICE-SLAM layout: ``results/frame*.jpg`` and ``traj.txt``."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from mgslam.camera import Intrinsics
from mgslam.data.folder import (
    ImageListReader,
    calib_intrinsics,
    check_rate,
    first_image_size,
    load_gt,
    natural_key,
)
from mgslam.errors import MgslamError
from mgslam.trajectory import Trajectory

REPLICA_CAMERA = Intrinsics(600.0, 600.0, 599.5, 339.5, 1200, 680)
REPLICA_RATE = 30.0  # Hz; the renders carry no timestamps


def read_matrix_lines(path: Path) -> np.ndarray:
    """(N, 4, 4) camera-to-world matrices, one per line as 16 row-major numbers."""
    try:
        text = path.read_text()
    except (OSError, UnicodeDecodeError) as exc:
        raise MgslamError(f"cannot read: {exc}", path) from None
    poses: list[list[float]] = []
    for number, raw in enumerate(text.splitlines(), start=1):
        line = raw.strip()
        if not line or line.startswith("#"):
            continue
        parts = line.split()
        if len(parts) != 16:
            raise MgslamError(
                f"expected 16 numbers (a 4x4 matrix), found {len(parts)}", path, number
            )
        try:
            values = [float(p) for p in parts]
        except ValueError:
            raise MgslamError(f"not a number in {line[:60]!r}", path, number) from None
        if not np.all(np.isfinite(values)):
            raise MgslamError("non-finite value", path, number)
        poses.append(values)
    return np.asarray(poses, dtype=np.float64).reshape(-1, 4, 4)


class ReplicaReader(ImageListReader):
    """NICE-SLAM's Replica renders: 1200x680, fx = fy = 600, cx = 599.5, cy = 339.5.

    Frames are ``results/frame*.jpg`` in numeric order (depth images are ignored); timestamps are
    index / 30 Hz since the renders have none. ``traj.txt`` (one camera-to-world matrix per frame)
    is the ground truth unless ``gt`` names another trajectory file.
    """

    kind = "replica"

    def __init__(
        self,
        root: str | Path,
        width: int = 640,
        height: int = 480,
        calib: str | Path | None = None,
        gt: str | Path | None = None,
        rate: float = REPLICA_RATE,
    ):
        super().__init__(root, width, height)
        check_rate(rate)
        results = self.root / "results"
        if not results.is_dir():
            raise MgslamError("not a Replica (NICE-SLAM) sequence: no results/ folder", self.root)
        paths = sorted(
            (p for p in results.glob("frame*.jpg") if p.is_file()),
            key=lambda p: natural_key(p.name),
        )
        if not paths:
            raise MgslamError("no frames: no results/frame*.jpg", self.root)
        stamps = np.arange(len(paths), dtype=np.float64) / rate
        raw = REPLICA_CAMERA
        if calib is not None:
            raw = calib_intrinsics(calib, *first_image_size(paths))
        if gt is not None:
            self._setup(paths, stamps, raw, ground_truth=load_gt(gt))
            return
        traj = self.root / "traj.txt"
        if not traj.is_file():
            self._setup(paths, stamps, raw)
            return
        poses = read_matrix_lines(traj)
        if len(poses) != len(paths):
            raise MgslamError(f"{len(poses)} poses for {len(paths)} frames in results/", traj)
        self._setup(paths, stamps, raw, list(poses), Trajectory(stamps, poses))
