"""The window and the patch lifetime can span the same time at frame rates above a reference."""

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


@pytest.mark.parametrize(
    ("reference", "rate", "window", "lifetime"),
    [("0", 31.19, 10, 13), ("15", None, 10, 13), ("15", 10.0, 10, 13), ("15", 31.19, 21, 27)],
)
def test_tracker_window_follows_the_rate(
    reference: str, rate: float | None, window: int, lifetime: int
) -> None:
    overrides = ["mapping.enabled=false", "loop.enabled=false"]
    assert load_config(overrides=overrides)["frontend"]["reference_rate"] == 0.0  # off by default
    config = load_config(overrides=[*overrides, f"frontend.reference_rate={reference}"])
    front = config["frontend"]
    assert (front["optimization_window"], front["patch_lifetime"]) == (10, 13)
    tracker = build_pipeline(config, synthetic_intrinsics(64, 48), frame_rate=rate).tracker
    assert (tracker.window, tracker.lifetime) == (window, lifetime)


def test_frame_list_rate_is_the_median_step() -> None:
    intrinsics = synthetic_intrinsics(8, 6)
    stamps = [0.0, 0.032, 0.064, 0.130, 0.162]  # one dropped frame does not halve the rate
    frames = [Frame(i, t, np.zeros((6, 8, 3), np.uint8), intrinsics) for i, t in enumerate(stamps)]
    reader = FrameList(frames)
    assert reader.frame_rate() == pytest.approx(1 / 0.032)
    assert reader.frame_rate(2) == pytest.approx(1 / 0.081)  # steps 0.064, 0.098
