"""Window edges in turns: the camera rotation that gates them (``frontend.max_edge_rotation``)."""

from __future__ import annotations

import numpy as np

from mgslam.camera import Intrinsics
from mgslam.frontend.edges import WindowEdges
from mgslam.frontend.patch_graph import PatchGraph
from mgslam.frontend.projection import PatchProjector


class _Backend:
    """Poses by frame and inverse depths by patch id: all a projector reads."""

    def __init__(self, poses: dict[int, np.ndarray], depths: np.ndarray):
        self._poses, self._depths = poses, depths

    def poses(self, frames: np.ndarray) -> np.ndarray:
        return np.stack([self._poses[int(f)] for f in frames])

    def pose(self, frame: int) -> np.ndarray:
        return self._poses[frame]

    def depths(self, ids: np.ndarray) -> np.ndarray:
        return self._depths[ids]


def _yaw(degrees: float) -> np.ndarray:
    pose = np.eye(4)
    a = np.radians(degrees)
    pose[:3, :3] = [[np.cos(a), 0.0, np.sin(a)], [0.0, 1.0, 0.0], [-np.sin(a), 0.0, np.cos(a)]]
    return pose


def test_edges_skip_frames_the_camera_turned_away_from() -> None:
    """max_rotation: no edge from a host whose camera turned more than that, either way."""
    graph = PatchGraph(frames=[0, 1, 2])
    centres = np.array([[300.0, 200.0], [340.0, 260.0], [320.0, 240.0]])
    for f in (0, 1, 2):
        graph.add_patches(f, centres, np.zeros((3, 3), dtype=np.uint8))
    poses = {0: _yaw(0.0), 1: _yaw(8.0), 2: _yaw(12.0)}
    backend = _Backend(poses, np.full(9, 0.1))
    projector = PatchProjector(graph, backend, Intrinsics(500.0, 500.0, 320.0, 240.0, 640, 480))
    edges = WindowEdges(graph, backend, projector, None, {2: None}, {}, huber=1.0, max_rotation=10)
    no = type("T", (), {"confidence": np.zeros(0), "targets": np.zeros((0, 2))})()
    ids = np.zeros(0, dtype=np.int64)
    hosts = [r[0] for r in edges.forward_requests(2, [0, 1], ids, no, poses[2])]
    assert hosts == [1]  # frame 0 is 12 degrees away, frame 1 only 4
    assert [r[1] for r in edges.backward_requests(0, [2])] == []
    edges.max_rotation = 0.0  # off
    hosts = [r[0] for r in edges.forward_requests(2, [0, 1], ids, no, poses[2])]
    assert hosts == [0, 1]
    assert [r[1] for r in edges.backward_requests(0, [2])] == [2]
