"""Pixel thresholds given for 640 px wide images scale with the image width."""

from __future__ import annotations

import pytest

from mgslam.camera import REFERENCE_WIDTH, Intrinsics
from mgslam.config import load_config
from mgslam.pipeline import build_pipeline


def test_pixel_scale_is_width_over_reference() -> None:
    assert REFERENCE_WIDTH == 640.0
    assert Intrinsics(500, 500, 320, 240, 640, 480).pixel_scale == 1.0
    assert Intrinsics(593, 593, 500, 150, 1024, 310).pixel_scale == pytest.approx(1.6)
    assert Intrinsics(300, 300, 160, 120, 320, 240).resized(640, 480).pixel_scale == 1.0


@pytest.mark.parametrize(("width", "height", "expected"), [(640, 480, 1.5), (1024, 310, 2.4)])
def test_huber_threshold_scales_with_the_width(width: int, height: int, expected: float) -> None:
    config = load_config(overrides=["mapping.enabled=false", "loop.enabled=false"])
    assert config["backend"]["huber"] == 1.5
    intrinsics = Intrinsics(0.9 * width, 0.9 * width, width / 2, height / 2, width, height)
    tracker = build_pipeline(config, intrinsics).tracker
    assert tracker.huber == pytest.approx(expected)


def test_zero_huber_stays_off() -> None:
    config = load_config(
        overrides=["mapping.enabled=false", "loop.enabled=false", "backend.huber=0"]
    )
    tracker = build_pipeline(config, Intrinsics(900, 900, 600, 180, 1241, 376)).tracker
    assert tracker.huber == 0.0
