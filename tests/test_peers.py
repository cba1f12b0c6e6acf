"""Peer baselines (ORB VO, COLMAP incremental mapping) on a tiny sequence of the exact room.

The frames come from ``exact_room`` (beside this file): the same bytes on every CPU, which the
built-in renderer does not promise. The peers' own numerics still differ between CPUs (OpenCV
picks its SIMD kernels at run time) and ORB VO is chaotic in them. Its figures on this sequence
in 32 runs (the plain one, one with OpenCV's optimized kernels off, and 30 with +-1 grey level on
0.5 or 2 % of every frame's pixels): ATE 2.9-4.9 % of the path, rotation error 0.53-0.70 degrees
per frame pair. The bounds are 1.5 times the worst of those; shuffled poses (26-28 %, 22-30
degrees) and inverted ones (4.8 degrees) fail them. COLMAP: 0.06-0.07 % in 12 such runs.
"""

from __future__ import annotations

import hashlib
from pathlib import Path

import exact_room
import numpy as np
import pytest

from mgslam.bench.orb_vo import orb_vo
from mgslam.bench.peers import colmap_mapping, peer_ate, select_keyframes
from mgslam.errors import MgslamError
from mgslam.eval.metrics import ate, rpe
from mgslam.geometry import invert_pose
from mgslam.trajectory import Trajectory

ORB_ATE = 0.075  # of the path length (the camera moves 2.15 m)
ORB_ROTATION_DEG = 1.0  # RPE rotation RMSE per frame pair (the camera turns 2.65 degrees a frame)
# sha256 of the 30 frames' RGB bytes: a change means the input changed, not the peers
FRAMES_SHA256 = "600960bd265be3ea87a39ee69ad341ecf857426c7a07faaa261e0191d8724d6c"


@pytest.fixture(scope="module")
def tiny():
    """30 frames at 320x240 and 5 Hz along 77 degrees of an ellipse in the exact room."""
    return exact_room.frames(30, 5.0, 320, 240)


def orb_errors(gt: Trajectory, traj: Trajectory) -> tuple[float, float]:
    """Sim(3) ATE as a fraction of the path, and the RPE rotation RMSE (degrees) per frame."""
    try:
        error = ate(gt, traj, "sim3", 0.02).rmse  # as peer_ate
        rotation = rpe(gt, traj, 1, "sim3", 0.02).rot_deg.rmse
    except MgslamError:  # too few poses to align
        return float("inf"), float("inf")
    return error / gt.path_length(), rotation


def orb_accurate(gt: Trajectory, traj: Trajectory) -> bool:
    ate_fraction, rotation = orb_errors(gt, traj)
    return ate_fraction < ORB_ATE and rotation < ORB_ROTATION_DEG


def test_tiny_frames_are_the_same_bytes_on_every_machine(tiny) -> None:
    frames, gt = tiny
    digest = hashlib.sha256(b"".join(f.image.tobytes() for f in frames)).hexdigest()
    assert digest == FRAMES_SHA256, "exact_room renders other images: measure the bounds again"
    assert len(gt) == 30 and gt.path_length() == pytest.approx(2.1515, abs=1e-4)


def test_orb_vo_tracks_the_tiny_sequence(tiny) -> None:
    frames, gt = tiny
    result = orb_vo(frames)
    assert result.name == "orb-vo" and result.frames == len(frames) == 30
    assert result.registered >= 27  # at most the frames before the two-view start are lost
    assert result.seconds > 0 and result.stats["keyframes"] >= 3
    ate_fraction, rotation = orb_errors(gt, result.trajectory)
    assert ate_fraction < ORB_ATE and rotation < ORB_ROTATION_DEG, (ate_fraction, rotation)
    # the bounds tell a broken estimate: poses out of order, or world-to-camera ones
    t = result.trajectory
    shuffled = Trajectory(t.timestamps, t.poses[np.random.default_rng(0).permutation(len(t))])
    inverted = Trajectory(t.timestamps, invert_pose(t.poses))
    assert not orb_accurate(gt, shuffled) and not orb_accurate(gt, inverted)


def test_orb_vo_without_motion_gives_no_poses(tiny) -> None:
    frames, gt = tiny
    still = [frames[0]] * 5
    result = orb_vo(still)
    assert result.registered == 0 and peer_ate(gt, result) is None


def test_colmap_maps_the_keyframes(tiny, tmp_path: Path) -> None:
    frames, gt = tiny
    chosen = select_keyframes(frames, [f.timestamp for f in frames[::3]])
    assert [f.index for f in chosen] == list(range(0, 30, 3))
    result = colmap_mapping(chosen, work_dir=tmp_path / "colmap", max_features=1024)
    assert result.name == "colmap" and result.frames == 10
    assert result.registered >= 8
    error = peer_ate(gt, result)
    assert error is not None and error < 0.05 * gt.path_length()
    assert (tmp_path / "colmap" / "database.db").is_file()


def test_peers_refuse_no_frames() -> None:
    with pytest.raises(MgslamError):
        orb_vo([])
    with pytest.raises(MgslamError):
        colmap_mapping([])
