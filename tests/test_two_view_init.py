"""The two-view initialization's direction of travel on real driving frames."""

from __future__ import annotations

import numpy as np
import pytest
from shared_data import SHARED_DATA

from mgslam.data.detect import open_sequence
from mgslam.frontend.flow import to_grey
from mgslam.frontend.initializer import Initializer
from mgslam.frontend.sampler import RandomSampler


def test_first_pair_of_kitti_curve_gets_the_heading_for_every_sampling() -> None:
    """kitti_clip2's frames 0 and 1 (1 m forward, points 20-40 m away) from 20 samplings of
    384 tracks: OpenCV's plain RANSAC put 4 of them 5-55 degrees off the true direction (one
    run then ended 42 cm off, against 7-20 cm), MAGSAC++ keeps all within 3.3 degrees."""
    clip = SHARED_DATA / "real" / "kitti_clip2"
    if not clip.is_dir():
        pytest.skip(f"the real KITTI clip {clip} is absent (set MGSLAM_DATA)")
    reader = open_sequence(clip, width=1024, height=480)
    frames = [frame for _, frame in zip(range(2), reader, strict=False)]
    truth = reader.ground_truth()
    assert truth is not None
    relative = np.linalg.inv(truth.poses[1]) @ truth.poses[0]
    heading = relative[:3, 3] / np.linalg.norm(relative[:3, 3])
    errors = []
    for seed in range(20):
        init = Initializer()
        points = RandomSampler(border=8, seed=seed).sample(frames[0].image, 384)
        init.start(frames[0], to_grey(frames[0].image), points)
        view = init.geometry(init.add(frames[1], to_grey(frames[1].image)), reader.intrinsics.K)
        assert view is not None
        cosine = float(np.clip(view.relative[:3, 3] @ heading, -1.0, 1.0))
        errors.append(np.degrees(np.arccos(cosine)))
    assert max(errors) < 5.0, np.round(errors, 1)
