"""Frames already in memory (rendered, or decoded elsewhere) as a sequence reader."""

from __future__ import annotations

from collections.abc import Iterator, Sequence
from pathlib import Path

import numpy as np

from mgslam.camera import Intrinsics
from mgslam.data.base import SequenceReader
from mgslam.data.frame import Frame
from mgslam.trajectory import Trajectory


class FrameList(SequenceReader):
    """A reader over a list of frames with an optional ground truth; ``name`` names the run."""

    kind = "synthetic"

    def __init__(self, frames: Sequence[Frame], gt: Trajectory | None = None, name: str = "frames"):
        if not frames:
            raise ValueError("a frame list needs at least one frame")
        first = frames[0].intrinsics
        super().__init__(Path(name), first.width, first.height)
        self.frames = list(frames)
        self.gt = gt
        self._intrinsics = first

    @property
    def intrinsics(self) -> Intrinsics:
        return self._intrinsics

    def __len__(self) -> int:
        return len(self.frames)

    def __iter__(self) -> Iterator[Frame]:
        return iter(self.frames)

    @property
    def timestamps(self) -> np.ndarray:
        return np.array([f.timestamp for f in self.frames], dtype=np.float64)

    def ground_truth(self) -> Trajectory | None:
        return self.gt
