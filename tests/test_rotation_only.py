"""Rotation-only poses: a camera that never moves enough to initialize is posed by frame-to-frame
homographies, its positions at the origin; a pan does not initialize; the frames before a late
initialization are posed by their rotations at the first keyframe's position."""

from __future__ import annotations

from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

from mgslam.config import load_config
from mgslam.data.frame import Frame
from mgslam.data.memory import FrameList
from mgslam.data.synthetic import build_scene, render_view, synthetic_intrinsics
from mgslam.frontend.initializer import rotation_residual
from mgslam.frontend.rotation_only import RotationOnlyTracker, homography_rotation
from mgslam.geometry import make_pose, nearest_rotation, rotation_angle
from mgslam.slam import RunResult, run_slam
from mgslam.trajectory import Trajectory

RATE = 15.0


def test_homography_rotation_inverts_the_infinite_homography() -> None:
    K = synthetic_intrinsics(320, 240).K
    r_10 = Rotation.from_rotvec([0.02, -0.05, 0.1]).as_matrix()
    H = 3.7 * K @ r_10 @ np.linalg.inv(K)  # any scale
    np.testing.assert_allclose(homography_rotation(H, K), r_10, atol=1e-12)


LOOKS_ALONG_X = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]]).T
CENTRE = np.array([0.0, 0.0, 1.4])


def test_nearest_rotation_is_proper_and_keeps_a_rotation() -> None:
    r = Rotation.from_rotvec([0.3, -0.2, 0.5]).as_matrix()
    np.testing.assert_allclose(nearest_rotation(2.5 * r), r, atol=1e-12)
    flipped = nearest_rotation(r @ np.diag([1.0, 1.0, -1.0]))  # a reflection: nearest proper one
    assert np.isclose(np.linalg.det(flipped), 1.0)
    np.testing.assert_allclose(flipped @ flipped.T, np.eye(3), atol=1e-12)


def test_rotation_residual_is_zero_for_a_turn_and_the_parallax_otherwise() -> None:
    K = synthetic_intrinsics(320, 240).K
    rng = np.random.default_rng(0)
    points = np.c_[rng.uniform(-1, 1, (60, 2)), rng.uniform(1.0, 4.0, 60)]  # camera 0
    turn = Rotation.from_rotvec([0.02, -0.05, 0.01]).as_matrix()

    def pixels(p: np.ndarray) -> np.ndarray:
        q = p @ K.T
        return q[:, :2] / q[:, 2:]

    p0 = pixels(points)
    assert rotation_residual(p0, pixels(points @ turn.T), K) < 1e-9
    sideways = rotation_residual(p0, pixels(points @ turn.T + [0.1, 0.0, 0.0]), K)
    print(f"10 cm sideways: {sideways:.2f} px not explained by a turn")
    assert sideways > 2.0


def _rendered(poses: list[np.ndarray], name: str, width: int, height: int) -> FrameList:
    """Frames of room 0 seen from camera-to-world ``poses`` at RATE Hz, with them as truth."""
    intrinsics = synthetic_intrinsics(width, height)
    scene = build_scene(0)
    stamps = np.arange(len(poses)) / RATE
    frame_list = [
        Frame(k, stamps[k], render_view(scene, pose, intrinsics)[0], intrinsics)
        for k, pose in enumerate(poses)
    ]
    return FrameList(frame_list, Trajectory(stamps, np.array(poses)), name)


def _held_still(frames: int, width: int = 320, height: int = 240) -> FrameList:
    """A camera held in the room: its centre fixed, turning by a few tenths of a degree."""
    poses = []
    for k in range(frames):
        wobble = np.radians([0.4 * np.sin(k / 4), 0.5 * np.sin(k / 5 + 1), 0.3 * np.sin(k / 3)])
        turn = Rotation.from_rotvec(wobble).as_matrix()
        poses.append(make_pose(LOOKS_ALONG_X @ turn, CENTRE))
    return _rendered(poses, "held-still", width, height)


def _pan_then_move(pan: int, move: int, width: int = 160, height: int = 120) -> FrameList:
    """A camera turning 0.86 degrees a frame about its centre for ``pan`` frames, then moving
    sideways 2 cm a frame, turning 0.5 degrees, for ``move`` frames."""
    poses = []
    for k in range(pan + move):
        yaw = np.radians(0.86) * min(k, pan) + np.radians(0.5) * max(0, k - pan)
        rotation = LOOKS_ALONG_X @ Rotation.from_rotvec([0.0, yaw, 0.0]).as_matrix()
        poses.append(make_pose(rotation, CENTRE + rotation @ [0.02 * max(0, k - pan), 0, 0]))
    return _rendered(poses, "pan", width, height)


def _run(frames: FrameList, out: Path) -> RunResult:
    config = load_config(
        "synthetic", overrides=[{"loop": {"enabled": False}, "mapping": {"enabled": False}}]
    )
    return run_slam(frames, config, out, progress=False)


def _rotation_errors(truth: np.ndarray, est: np.ndarray, anchor: int = 0) -> np.ndarray:
    """Degrees between the rotations (n, 3, 3) of both relative to their frame ``anchor``."""
    truth = np.einsum("ji,njk->nik", truth[anchor], truth)
    est = np.einsum("ji,njk->nik", est[anchor], est)
    return np.degrees(rotation_angle(np.einsum("nji,njk->nik", truth, est)))


def test_a_camera_held_still_is_posed_by_rotation_alone(tmp_path: Path) -> None:
    frames = _held_still(30)
    result = _run(frames, tmp_path / "run")
    s = result.summary
    assert not s["initialized"] and s["rotation_only"]
    assert s["frames_with_pose"] == 30 and s["lost_frames"] == [] and s["keyframes"] == 0
    assert s["rotation_only_frames"] == list(range(30))
    est = result.trajectory
    assert np.all(est.positions == 0.0)
    gt = frames.ground_truth()
    assert gt is not None
    error = _rotation_errors(gt.poses[:, :3, :3], est.poses[:, :3, :3])
    turned = _rotation_errors(gt.poses[:, :3, :3], np.tile(np.eye(3), (30, 1, 1))).max()
    print(f"turned up to {turned:.2f} deg, error up to {error.max():.3f} deg")
    assert turned > 0.5 and error.max() < 0.2 * turned
    assert (tmp_path / "run" / "trajectory.tum").is_file()


def test_a_pan_does_not_initialize(tmp_path: Path) -> None:
    # without the rotation test of the two-view geometry this pan initialized at frames 0-5
    frames = _pan_then_move(48, 0)
    result = _run(frames, tmp_path / "run")
    s = result.summary
    assert not s["initialized"] and s["rotation_only"] and s["frames_with_pose"] == 48
    assert np.all(result.trajectory.positions == 0.0)
    gt = frames.ground_truth()
    assert gt is not None
    error = _rotation_errors(gt.poses[:, :3, :3], result.trajectory.poses[:, :3, :3])
    print(f"pan of {0.86 * 47:.1f} deg, rotation error up to {error.max():.3f} deg")
    assert error.max() < 1.0


def test_frames_before_a_late_initialization_are_posed_by_rotation(tmp_path: Path) -> None:
    frames = _pan_then_move(40, 40)
    result = _run(frames, tmp_path / "run")
    s = result.summary
    first = s["segments"][0]
    print(f"initialized at frame {first}, ATE {s['ate']['ate.rmse'] * 100:.2f} cm")
    assert s["initialized"] and 0 < first <= 40
    assert s["rotation_only_frames"] == list(range(first)) and s["lost_frames"] == []
    assert s["frames_with_pose"] == 80
    est, gt = result.trajectory, frames.ground_truth()
    assert gt is not None and len(est) == 80
    np.testing.assert_array_equal(est.positions[:first], np.tile(est.positions[first], (first, 1)))
    error = _rotation_errors(gt.poses[: first + 1, :3, :3], est.poses[: first + 1, :3, :3], first)
    print(f"rotation error before it up to {error.max():.3f} deg")
    assert error.max() < 1.0
    assert s["ate"]["ate.rmse"] < 0.02


def test_each_frame_is_posed_once_and_a_frame_without_matches_keeps_the_rotation() -> None:
    K = synthetic_intrinsics(160, 120).K
    tracker = RotationOnlyTracker(K)
    flat = np.full((120, 160), 128, np.uint8)
    tracker.add(0, 0.0, flat)
    tracker.add(0, 0.0, flat)
    tracker.add(1, 0.1, flat)
    assert tracker.frames == [0, 1] and tracker.unmatched == [1]
    np.testing.assert_array_equal(tracker.trajectory().poses, np.tile(np.eye(4), (2, 1, 1)))
