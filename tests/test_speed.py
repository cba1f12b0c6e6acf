"""The speed reference: its workload runs on a sequence's frames, the ratio and the medians."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest

from mgslam.bench.speed import SpeedPair, reference_fps, reference_images, summarize
from mgslam.errors import MgslamError


def _frames(folder: Path, count: int = 4) -> None:
    rng = np.random.default_rng(0)
    base = cv2.GaussianBlur((rng.random((120, 160)) * 255).astype(np.uint8), (5, 5), 0)
    (folder / "rgb").mkdir(parents=True)
    for i in range(count):
        shifted = np.roll(base, 2 * i, axis=1)
        cv2.imwrite(str(folder / "rgb" / f"{i:04d}.png"), shifted)


def test_reference_runs_on_the_sequence_frames(tmp_path: Path) -> None:
    _frames(tmp_path)
    images = reference_images(tmp_path)
    assert [p.name for p in images] == ["0000.png", "0001.png", "0002.png", "0003.png"]
    assert reference_fps(images) > 0


def test_reference_refuses_a_folder_without_frames(tmp_path: Path) -> None:
    with pytest.raises(MgslamError, match="no image frames"):
        reference_images(tmp_path)


def test_unreadable_frame_is_named(tmp_path: Path) -> None:
    _frames(tmp_path, 2)
    (tmp_path / "rgb" / "0001.png").write_bytes(b"not a png")
    with pytest.raises(MgslamError, match="0001.png"):
        reference_fps(reference_images(tmp_path))


def test_ratio_divides_by_the_mean_of_the_references_around_it() -> None:
    pairs = [SpeedPair(20.0, (80.0, 120.0), 1.5, None), SpeedPair(30.0, (100.0, 100.0), None, 0.01)]
    assert pairs[0].ratio == pytest.approx(0.2)
    s = summarize(pairs)
    assert s["ratio"] == pytest.approx(0.25)
    assert s["startup_s"] == pytest.approx(1.5)
    assert s["reference_fps"] == pytest.approx(100.0)
