"""The window and the patch lifetime span the same time at frame rates above the reference."""

from __future__ import annotations

import numpy as np
import pytest

from mgslam.config import load_config
from mgslam.data.frame import Frame
from mgslam.data.memory import FrameList
from mgslam.data.synthetic import synthetic_intrinsics
from mgslam.frontend.window import frames_at_rate
from mgslam.pipeline import build_pipeline


@pytest.mark.parametrize(
    ("rate", "expected"),
    [(None, 10), (10.0, 10), (15.0, 10), (20.0, 13), (31.19, 21), (60.0, 40), (1000.0, 40)],
)
def test_frames_at_rate_scales_up_only(rate: float | None, expected: int) -> None:
    assert frames_at_rate(10, rate, 15.0) == expected


def test_zero_reference_keeps_the_count() -> None:
    assert frames_at_rate(13, 120.0, 0.0) == 13


@pytest.mark.parametrize(("rate", "window", "lifetime"), [(None, 10, 13), (31.19, 21, 27)])
def test_tracker_window_follows_the_rate(rate: float | None, window: int, lifetime: int) -> None:
    config = load_config(overrides=["mapping.enabled=false", "loop.enabled=false"])
    front = config["frontend"]
    assert (front["optimization_window"], front["patch_lifetime"]) == (10, 13)
    assert front["reference_rate"] == 15.0
    tracker = build_pipeline(config, synthetic_intrinsics(64, 48), frame_rate=rate).tracker
    assert (tracker.window, tracker.lifetime) == (window, lifetime)


def test_frame_list_rate_is_the_median_step() -> None:
    intrinsics = synthetic_intrinsics(8, 6)
    stamps = [0.0, 0.032, 0.064, 0.130, 0.162]  # one dropped frame does not halve the rate
    frames = [Frame(i, t, np.zeros((6, 8, 3), np.uint8), intrinsics) for i, t in enumerate(stamps)]
    reader = FrameList(frames)
    assert reader.frame_rate() == pytest.approx(1 / 0.032)
    assert reader.frame_rate(2) == pytest.approx(1 / 0.081)  # steps 0.064, 0.098
