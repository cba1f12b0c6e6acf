"""The unit of data that flows from a dataset reader into the system."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from mgslam.camera import Intrinsics


@dataclass
class Frame:
    """One input image: RGB uint8 HxWx3, undistorted and resized to ``intrinsics``.

    ``gt_pose`` is the ground-truth camera-to-world 4x4 pose where the dataset has one.
    """

    index: int
    timestamp: float
    image: np.ndarray
    intrinsics: Intrinsics
    gt_pose: np.ndarray | None = None
    path: str | None = None
