"""The final pass over the dropped frames (``mgslam.frontend.nonkeyframes``): the pose-only
normal equations, the refinement of perturbed poses, and a tracked run that repeats."""

from __future__ import annotations

from pathlib import Path

import gtsam
import numpy as np
import pytest

from mgslam.backend.batch import BatchBackend
from mgslam.backend.solvers import EdgeBatch
from mgslam.config import load_config
from mgslam.data.frame import Frame
from mgslam.data.memory import FrameList
from mgslam.data.synthetic import build_scene, camera_path, render_view, synthetic_intrinsics
from mgslam.factors.reprojection import PairEdges, pair_quadratics, target_normal_equations
from mgslam.frontend.nonkeyframes import NonKeyframes
from mgslam.frontend.records import FrameRecord
from mgslam.frontend.tracker import Tracker
from mgslam.geometry import invert_pose, make_pose, rotation_angle
from mgslam.slam import run_slam

CALIB = (300.0, 300.0, 160.0, 120.0)


def _pose(rotvec: tuple[float, float, float], t: tuple[float, float, float]) -> np.ndarray:
    return make_pose(gtsam.Rot3.Expmap(np.asarray(rotvec)).matrix(), np.asarray(t))


def _project(pose: np.ndarray, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Pixels and depths of world ``points`` in a camera at ``pose`` (camera-to-world)."""
    cam = (points - pose[:3, 3]) @ pose[:3, :3]
    fx, fy, cx, cy = CALIB
    pixels = np.stack([fx * cam[:, 0] / cam[:, 2] + cx, fy * cam[:, 1] / cam[:, 2] + cy], 1)
    return pixels, cam[:, 2]


class _Scene:
    """Two keyframes hosting patches of random world points, seen by a frame between them."""

    def __init__(self, rng: np.random.Generator, patches: int = 60):
        self.keyframes = {0: np.eye(4), 1: _pose((0.0, 0.05, 0.0), (0.3, 0.0, 0.05))}
        self.truth = _pose((0.01, 0.02, -0.01), (0.15, 0.02, 0.01))
        self.backend = BatchBackend()
        self.pixels, self.points = {}, {}
        for frame, pose in self.keyframes.items():
            self.backend.add_pose(frame, pose)
            points = rng.uniform((-1.0, -0.7, 3.0), (1.0, 0.7, 6.0), (patches, 3))
            points = points @ pose[:3, :3].T + pose[:3, 3]
            pixels, depth = _project(pose, points)
            ids = np.arange(patches) + frame * patches
            self.backend.add_depths(frame, ids, 1.0 / depth)
            self.pixels[frame], self.points[frame] = pixels, points

    def batches(self, target: int, pose: np.ndarray, noise: float, rng: np.random.Generator):
        """Edge batches from both keyframes into a frame at ``pose``, targets with pixel
        ``noise``."""
        out = []
        for host in self.keyframes:
            targets = _project(pose, self.points[host])[0] + rng.normal(0, noise, (60, 2))
            edges = PairEdges(CALIB, np.arange(60), self.pixels[host], targets, np.ones(60), 1.5)
            out.append(EdgeBatch(host, target, edges))
        return out


def _error(a: np.ndarray, b: np.ndarray) -> tuple[float, float]:
    """Rotation (deg) and translation between two poses."""
    rel = invert_pose(a) @ b
    return float(np.degrees(rotation_angle(rel[:3, :3]))), float(np.linalg.norm(rel[:3, 3]))


def test_target_normal_equations_are_the_target_blocks_of_the_pair_quadratics() -> None:
    rng = np.random.default_rng(1)
    scene = _Scene(rng)
    targets = [_pose((0.0, 0.01, 0.0), (0.1, 0.0, 0.0)), _pose((0.02, 0.0, 0.0), (0.2, 0.1, 0))]
    edges, points = [], []
    for pose in targets:
        for batch in scene.batches(2, pose, 3.0, rng):  # outliers beyond the Huber threshold
            edges.append(batch.edges)
            host = batch.host
            points.append((scene.keyframes[host], pose, scene.backend.host_depths(host)))
    hessians, gradients, errors = target_normal_equations(edges, points, np.array([0, 2]))
    quads = pair_quadratics(edges, points)
    for group, batches in enumerate((quads[:2], quads[2:])):
        hessian = sum(q.pose[6:, 6:] for q in batches)
        np.testing.assert_allclose(hessians[group], hessian, atol=1e-9 * np.abs(hessian).max())
        np.testing.assert_allclose(gradients[group], -sum(q.g_pose[6:] for q in batches))
        np.testing.assert_allclose(errors[group], sum(q.error for q in batches))


def test_refinement_brings_a_perturbed_frame_back() -> None:
    rng = np.random.default_rng(2)
    scene = _Scene(rng)
    perturbed = scene.truth @ _pose((0.01, -0.02, 0.015), (0.02, -0.03, 0.01))
    record = FrameRecord(0.1, 2, reference=0, relative=perturbed.copy())
    # a prior this weak leaves the exact minimum (the default pulls it 0.002 degrees here)
    refiner = NonKeyframes(scene.backend, iterations=10, rotation_sigma=1e3, translation_sigma=1e3)
    own = EdgeBatch(2, 1, scene.batches(1, scene.keyframes[1], 0.0, rng)[0].edges)
    refiner.keep(2, [*scene.batches(2, scene.truth, 0.0, rng), own])
    assert all(b.target == 2 for b in refiner.edges[2])  # edges into the frame only
    refiner.refine([record], keyframes=[0, 1])
    assert refiner.refined == [2]
    rotation, translation = _error(scene.truth, record.relative)
    assert rotation < 1e-6 and translation < 1e-7, (rotation, translation)


def test_noisy_edges_still_pull_the_pose_towards_the_truth() -> None:
    rng = np.random.default_rng(3)
    scene = _Scene(rng)
    start = scene.truth @ _pose((0.0, 0.01, 0.0), (0.01, 0.0, -0.02))
    record = FrameRecord(0.1, 2, reference=0, relative=start.copy())
    refiner = NonKeyframes(scene.backend)
    refiner.keep(2, scene.batches(2, scene.truth, 0.5, rng))
    refiner.refine([record], keyframes=[0, 1])
    before, after = _error(scene.truth, start), _error(scene.truth, record.relative)
    assert after[0] < 0.2 * before[0] and after[1] < 0.2 * before[1], (before, after)


def test_frames_without_enough_keyframe_edges_keep_their_pose() -> None:
    rng = np.random.default_rng(4)
    scene = _Scene(rng)
    start = scene.truth @ _pose((0.0, 0.01, 0.0), (0.01, 0.0, 0.0))
    records = [
        FrameRecord(0.1, 2, reference=0, relative=start.copy()),  # its hosts were dropped
        FrameRecord(0.2, 3, reference=0, relative=start.copy()),  # too few edges
        FrameRecord(0.3, 4, reference=0, relative=start.copy()),  # kept nothing (refiner off)
    ]
    refiner = NonKeyframes(scene.backend, min_edges=100)
    refiner.keep(2, scene.batches(2, scene.truth, 0.0, rng))
    refiner.keep(3, scene.batches(3, scene.truth, 0.0, rng)[:1])  # 60 edges
    NonKeyframes(scene.backend, iterations=0).keep(4, scene.batches(4, scene.truth, 0.0, rng))
    refiner.refine(records[:1], keyframes=[5])
    refiner.refine(records, keyframes=[0, 1])
    assert refiner.refined == [2]  # frame 2 once its hosts are keyframes
    for record in records[1:]:
        np.testing.assert_array_equal(record.relative, start)


@pytest.fixture(scope="module")
def frames() -> FrameList:
    """The first frames of the built-in loop at 320x240."""
    intrinsics = synthetic_intrinsics(320, 240)
    path = camera_path("loop", 400, 15.0, 0).subset(np.arange(30))
    scene = build_scene(0)
    return FrameList(
        [
            Frame(i, float(t), render_view(scene, pose, intrinsics)[0], intrinsics, pose)
            for i, (t, pose) in enumerate(zip(path.timestamps, path.poses, strict=True))
        ],
        path,
        "synthetic-nonkeyframes",
    )


def _run(frames: FrameList, out: Path, iterations: int = 3):
    overrides = {
        "loop": {"enabled": False},
        "mapping": {"enabled": False},
        "frontend": {"nonkeyframe_iterations": iterations},
    }
    return run_slam(frames, load_config("synthetic", overrides=[overrides]), out, progress=False)


@pytest.mark.slow
def test_tracked_run_refines_perturbed_nonkeyframes_and_repeats(
    frames: FrameList, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    final_pass = Tracker.refine_nonkeyframes
    refined: list[list[int]] = []

    def recorded(tracker: Tracker) -> None:
        final_pass(tracker)
        refined.append(list(tracker.nonkeyframes.refined))

    monkeypatch.setattr(Tracker, "refine_nonkeyframes", recorded)
    first = _run(frames, tmp_path / "first")
    _run(frames, tmp_path / "again")
    assert refined[0] and refined[0] == refined[1]
    assert first.summary["nonkeyframes_refined"] == len(refined[0])
    assert first.summary["ate_keyframes"]["ate.rmse"] > 0
    trajectories = [tmp_path / f"{run}/trajectory.tum" for run in ("first", "again")]
    assert trajectories[0].read_bytes() == trajectories[1].read_bytes()
    rng = np.random.default_rng(0)
    starts = []

    def perturbed_first(tracker: Tracker) -> None:
        for record in tracker.records:
            if record.frame in refined[0]:
                step = np.r_[rng.normal(0, 0.005, 3), rng.normal(0, 0.01, 3)]
                record.relative = record.relative @ gtsam.Pose3.Expmap(step).matrix()
        starts.append(tracker.trajectory())
        final_pass(tracker)

    monkeypatch.setattr(Tracker, "refine_nonkeyframes", perturbed_first)
    shaken = _run(frames, tmp_path / "shaken", iterations=8)
    rows = np.isin(first.trajectory.timestamps, frames.gt.timestamps[refined[0]])
    off_by = [
        np.linalg.norm(t.positions - first.trajectory.positions, axis=1)[rows]
        for t in (starts[0], shaken.trajectory)
    ]
    # the weak prior holds the perturbed pose: most of the perturbation goes, not all
    assert np.sqrt(np.mean(off_by[1] ** 2)) < 0.05 * np.sqrt(np.mean(off_by[0] ** 2)), off_by
    monkeypatch.setattr(Tracker, "refine_nonkeyframes", final_pass)
    off = _run(frames, tmp_path / "off", iterations=0)
    assert off.summary["nonkeyframes_refined"] == 0
    np.testing.assert_array_equal(off.keyframes.poses, first.keyframes.poses)
    assert not np.array_equal(off.trajectory.poses, first.trajectory.poses)
