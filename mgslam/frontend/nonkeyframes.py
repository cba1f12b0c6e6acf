"""The final pass over the frames the keyframe policy dropped.

A dropped frame leaves the graph with the pose it had then, relative to the keyframe before it;
the window optimized it for only a few frames. It keeps its measured edges (the flow of the
window's patches into it), and once tracking and loop closure are done each such frame's pose is
solved alone against the final keyframe poses and patch depths: the window's weighted,
Huber-robust reprojection errors, a few Gauss-Newton steps from its pose relative to the
keyframe, under a weak prior to that pose. Keyframes and depths stay as they are. All frames
are solved together, in vectorized passes of at most ``CHUNK_EDGES`` edges.
"""

from __future__ import annotations

import time
from collections.abc import Iterable
from dataclasses import dataclass, field

import gtsam
import numpy as np

from mgslam.backend.solvers import EdgeBatch, GraphBackend
from mgslam.factors.reprojection import target_normal_equations
from mgslam.frontend.records import FrameRecord
from mgslam.geometry import invert_pose

CHUNK_EDGES = 32768


def _log(poses: np.ndarray) -> np.ndarray:
    """Tangent vectors (n, 6) (omega, v) of poses (n, 4, 4)."""
    return np.array([gtsam.Pose3.Logmap(gtsam.Pose3(p)) for p in poses]).reshape(-1, 6)


def _exp(steps: np.ndarray) -> np.ndarray:
    return np.array([gtsam.Pose3.Expmap(s).matrix() for s in steps]).reshape(-1, 4, 4)


@dataclass
class PoseProblems:
    """Independent pose-only problems: per frame its edge batches from fixed hosts, and a prior
    that holds ``priors`` (camera-to-world) with ``sqrt_info`` (n, 6) on (rotation, translation).
    """

    batches: list[list[EdgeBatch]]
    points: list[list[tuple[np.ndarray, np.ndarray]]]  # per batch: host pose, host depths
    priors: np.ndarray
    sqrt_info: np.ndarray

    def systems(
        self, frames: np.ndarray, poses: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``J^T J``, ``J^T r`` and the cost of problems ``frames`` at ``poses``, prior included."""
        hessians, gradients, costs = np.zeros((len(frames), 6, 6)), np.zeros((len(frames), 6)), []
        start = 0
        while start < len(frames):
            stop, total = start, 0
            while stop < len(frames) and (stop == start or total <= CHUNK_EDGES):
                total += sum(len(b.edges) for b in self.batches[frames[stop]])
                stop += 1
            part = slice(start, stop)
            hessians[part], gradients[part], cost = self._edge_systems(frames[part], poses[part])
            costs.append(cost)
            start = stop
        info = self.sqrt_info[frames] ** 2
        error = _log(invert_pose(self.priors[frames]) @ poses)
        hessians[:, np.arange(6), np.arange(6)] += info
        gradients += info * error
        return hessians, gradients, np.concatenate(costs) + np.sum(info * error**2, axis=1)

    def _edge_systems(
        self, frames: np.ndarray, poses: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        edges, points, groups = [], [], []
        for f, pose in zip(frames, poses, strict=True):
            groups.append(len(edges))
            edges.extend(b.edges for b in self.batches[f])
            points.extend((host, pose, depths) for host, depths in self.points[f])
        return target_normal_equations(edges, points, np.asarray(groups))


def solve_poses(problems: PoseProblems, start: np.ndarray, iterations: int) -> np.ndarray:
    """Gauss-Newton from poses ``start`` (n, 4, 4), all problems at once; a problem whose step
    raises its cost stops there (the pose before the step stays)."""
    poses = start.copy()
    active = np.arange(len(poses))
    hessians, gradients, costs = problems.systems(active, poses)
    for _ in range(iterations):
        if not len(active):
            break
        try:
            steps = -np.linalg.solve(hessians, gradients[:, :, None])[:, :, 0]
        except np.linalg.LinAlgError:
            break
        finite = np.isfinite(steps).all(axis=1)
        steps[~finite] = 0.0
        trial = poses[active] @ _exp(steps)
        h, g, c = problems.systems(active, trial)
        better = finite & (c < costs)
        poses[active[better]] = trial[better]
        active = active[better]
        hessians, gradients, costs = h[better], g[better], c[better]
    return poses


@dataclass
class NonKeyframes:
    """Keeps the edges into dropped frames; refines their poses once tracking ends.

    The prior holds the pose a frame had relative to its keyframe with ``rotation_sigma``
    (rad) and ``translation_sigma`` (a share of the median depth of the patches it sees); a
    frame with fewer than ``min_edges`` edges from keyframes keeps its pose. ``iterations`` 0:
    no final pass (and no edges kept).
    """

    backend: GraphBackend
    iterations: int = 3
    rotation_sigma: float = 0.05
    translation_sigma: float = 0.05
    min_edges: int = 30
    edges: dict[int, list[EdgeBatch]] = field(default_factory=dict)
    refined: list[int] = field(default_factory=list)

    def keep(self, frame: int, batches: Iterable[EdgeBatch]) -> None:
        """The edge batches of dropped ``frame``: those into it are kept (none when off)."""
        if self.iterations > 0:
            self.edges[frame] = [b for b in batches if b.target == frame]

    def refine(self, records: list[FrameRecord], keyframes: Iterable[int]) -> float:
        """Refine every dropped frame's pose against ``keyframes``' poses and patch depths; the
        records keep the new pose relative to their keyframe. Returns the seconds it took."""
        t = time.perf_counter()
        keyframes = set(keyframes)
        chosen, batches = [], []
        for record in records:
            kept = self.edges.get(record.frame)
            if not kept or record.reference is None or record.reference not in keyframes:
                continue
            hosts = [b for b in kept if b.host in keyframes]
            if sum(len(b.edges) for b in hosts) >= self.min_edges:
                chosen.append(record)
                batches.append(hosts)
        if not chosen:
            return time.perf_counter() - t
        self.backend.prefetch()
        references = self.backend.poses([r.reference for r in chosen])
        start = references @ np.stack([r.relative for r in chosen])
        poses = solve_poses(self._problems(batches, start), start, self.iterations)
        for record, reference, pose in zip(chosen, references, poses, strict=True):
            if np.isfinite(pose).all():
                record.relative = invert_pose(reference) @ pose
                self.refined.append(record.frame)
        return time.perf_counter() - t

    def _problems(self, batches: list[list[EdgeBatch]], start: np.ndarray) -> PoseProblems:
        """The problems of edge ``batches`` into frames first posed at ``start``."""
        points, sqrt_info = [], []
        for frame_batches in batches:
            hosts = [
                (self.backend.pose(b.host), self.backend.host_depths(b.host)) for b in frame_batches
            ]
            points.append(hosts)
            seen = [
                depths[b.edges.slots] for (_, depths), b in zip(hosts, frame_batches, strict=True)
            ]
            inverse = np.concatenate(seen)
            positive = inverse[np.isfinite(inverse) & (inverse > 0)]
            scale = 1.0 / float(np.median(positive)) if len(positive) else 1.0  # median depth
            sigmas = [self.rotation_sigma] * 3 + [self.translation_sigma * scale] * 3
            sqrt_info.append(1.0 / np.asarray(sigmas))
        return PoseProblems(batches, points, start, np.asarray(sqrt_info))
