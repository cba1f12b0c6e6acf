"""ScanNet exports: ``color/<n>.jpg``, ``pose/<n>.txt`` and ``intrinsic/intrinsic_color.txt``."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from mgslam.camera import Intrinsics, checked
from mgslam.data.calib import read_matrix
from mgslam.data.folder import (
    ImageListReader,
    calib_intrinsics,
    check_rate,
    first_image_size,
    image_files,
    load_gt,
)
from mgslam.errors import MgslamError
from mgslam.trajectory import Trajectory

SCANNET_RATE = 30.0  # Hz


class ScannetReader(ImageListReader):
    """A ScanNet scene exported by the SensReader tool (colour frames only).

    Frames are ``color/*.jpg`` in numeric order of their stems, timestamps index / 30 Hz. Poses
    in ``pose/<stem>.txt`` are camera-to-world; ScanNet marks lost tracking with -inf/nan, and
    those frames (and frames without a pose file) get no ground truth.
    """

    kind = "scannet"

    def __init__(
        self,
        root: str | Path,
        width: int = 640,
        height: int = 480,
        calib: str | Path | None = None,
        gt: str | Path | None = None,
        rate: float = SCANNET_RATE,
    ):
        super().__init__(root, width, height)
        check_rate(rate)
        color = self.root / "color"
        if not color.is_dir():
            raise MgslamError("not a ScanNet export: no color/ folder", self.root)
        paths = image_files(color)
        if not paths:
            raise MgslamError("no frames: no images in color/", self.root)
        stamps = np.arange(len(paths), dtype=np.float64) / rate
        width0, height0 = first_image_size(paths)
        if calib is not None:
            raw = calib_intrinsics(calib, width0, height0)
        else:
            k = read_matrix(self.root / "intrinsic" / "intrinsic_color.txt")
            if k[0, 0] <= 0 or k[1, 1] <= 0:
                raise MgslamError(
                    "focal lengths must be positive",
                    self.root / "intrinsic" / "intrinsic_color.txt",
                )
            raw = checked(
                Intrinsics(k[0, 0], k[1, 1], k[0, 2], k[1, 2], width0, height0),
                self.root / "intrinsic" / "intrinsic_color.txt",
            )
        if gt is not None:
            self._setup(paths, stamps, raw, ground_truth=load_gt(gt))
            return
        poses = [self._pose(p.stem) for p in paths]
        valid = [i for i, p in enumerate(poses) if p is not None]
        truth = None
        if valid:
            truth = Trajectory(stamps[valid], np.stack([poses[i] for i in valid]))
        self._setup(paths, stamps, raw, poses, truth)

    def _pose(self, stem: str) -> np.ndarray | None:
        path = self.root / "pose" / f"{stem}.txt"
        if not path.is_file():
            return None
        pose = read_matrix(path, finite=False)
        return pose if np.all(np.isfinite(pose)) else None
