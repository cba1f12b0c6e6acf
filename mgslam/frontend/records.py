"""How every input frame gets its pose: a keyframe's from the graph, any other frame's relative
to a keyframe."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from mgslam.backend.solvers import GraphBackend
from mgslam.trajectory import Trajectory


@dataclass
class FrameRecord:
    """How an input frame's pose is obtained: from the graph, or relative to a keyframe."""

    timestamp: float
    frame: int
    reference: int | None = None
    relative: np.ndarray | None = None
    path: str | None = None


def rebase_dropped(
    records: list[FrameRecord], dropped: int, reference: int, relative: np.ndarray
) -> None:
    """Frame ``dropped`` left the graph: it and the frames that followed it since its record
    now follow frame ``reference``, ``relative`` the dropped frame's pose in it."""
    for record in reversed(records):
        if record.frame == dropped:
            record.reference, record.relative = reference, relative
            break
        if record.reference == dropped:
            record.reference, record.relative = reference, relative @ record.relative


def frame_trajectory(records: list[FrameRecord], backend: GraphBackend) -> Trajectory:
    """Every recorded frame's pose (keyframes from the backend, others relative to them)."""
    stamps, poses = [], []
    for record in records:
        if record.reference is None:
            pose = backend.pose(record.frame)
        else:
            pose = backend.pose(record.reference) @ record.relative
        stamps.append(record.timestamp)
        poses.append(pose)
    return Trajectory(np.asarray(stamps), np.asarray(poses).reshape(-1, 4, 4))


def graph_trajectory(records: list[FrameRecord], backend: GraphBackend) -> Trajectory:
    """The poses of the recorded frames that are in the graph."""
    keep = [r for r in records if r.reference is None]
    poses = backend.poses([r.frame for r in keep])
    return Trajectory(np.asarray([r.timestamp for r in keep]), poses)
