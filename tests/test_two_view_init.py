"""The two-view initialization's direction of travel where one essential-matrix estimator alone
goes wrong: forward driving with distant points, and a room's walls seen sideways."""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
import pytest
from shared_data import SHARED_DATA

from mgslam.data.detect import open_sequence
from mgslam.data.frame import Frame
from mgslam.data.synthetic import build_scene, camera_path, render_view, synthetic_intrinsics
from mgslam.frontend.flow import to_grey
from mgslam.frontend.initializer import Initializer
from mgslam.frontend.sampler import RandomSampler

Pair = tuple[list[Frame], np.ndarray, np.ndarray]  # two frames, their true poses, K


def kitti_pair() -> Pair:
    """kitti_clip2's frames 0 and 1 (1 m forward, points 20-40 m away)."""
    clip = SHARED_DATA / "real" / "kitti_clip2"
    if not clip.is_dir():
        pytest.skip(f"the real KITTI clip {clip} is absent (set MGSLAM_DATA)")
    reader = open_sequence(clip, width=1024, height=480)
    truth = reader.ground_truth()
    assert truth is not None
    frames = [frame for _, frame in zip(range(2), reader, strict=False)]
    return frames, truth.poses[:2], reader.intrinsics.K


def line41_pair() -> Pair:
    """The first two frames of the held-out synthetic line41 (6 cm along a wall 1-2 m away)."""
    scene, intrinsics = build_scene(41), synthetic_intrinsics()
    poses = camera_path("line", 150, 15.0, 41).poses[:2]
    frames = [
        Frame(i, i / 15.0, render_view(scene, pose, intrinsics)[0], intrinsics, pose)
        for i, pose in enumerate(poses)
    ]
    return frames, poses, intrinsics.K


@pytest.mark.parametrize("pair", [kitti_pair, line41_pair], ids=["kitti_clip2", "line41"])
def test_first_pair_gets_the_heading_for_every_sampling(pair: Callable[[], Pair]) -> None:
    """20 samplings of 384 tracks each: plain RANSAC alone put 5 of them 5-55 degrees off the
    true heading on kitti_clip2 and 8 of them 6-12 degrees off on line41, MAGSAC++ alone 3 of
    them 88 degrees off on line41; the better fit of the two keeps all within 3.6 degrees (the
    bound leaves room for other CPUs' last bits)."""
    frames, poses, k = pair()
    relative = np.linalg.inv(poses[1]) @ poses[0]
    heading = relative[:3, 3] / np.linalg.norm(relative[:3, 3])
    errors = []
    for seed in range(20):
        init = Initializer()
        points = RandomSampler(border=8, seed=seed).sample(frames[0].image, 384)
        init.start(frames[0], to_grey(frames[0].image), points)
        view = init.geometry(init.add(frames[1], to_grey(frames[1].image)), k)
        assert view is not None
        cosine = float(np.clip(view.relative[:3, 3] @ heading, -1.0, 1.0))
        errors.append(np.degrees(np.arccos(cosine)))
    assert max(errors) < 6.0, np.round(errors, 1)
