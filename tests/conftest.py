"""Shared test set-up: every test seeded alike, small synthetic frames, a tracked run folder."""

from __future__ import annotations

import mgslam  # noqa: F401 - before numpy: the SIMD level of the mgslam command (mgslam/simd.py)

# isort: split
import functools
import os
import random
import sys
from collections.abc import Callable
from pathlib import Path

import cv2
import numpy as np
import pytest

from mgslam.data.frame import Frame
from mgslam.data.memory import FrameList
from mgslam.data.synthetic import build_scene, camera_path, render_view, synthetic_intrinsics
from mgslam.trajectory import Trajectory

# The suite's own cache of rendered sequences (the built-in one among them), never the user's
# ~/.cache/mgslam: other mgslam processes on the machine neither see nor disturb it. It lives in
# the checkout's .pytest_cache, so the built-in sequence is rendered once per checkout; the
# commands the tests start in subprocesses inherit it.
CACHE = Path(__file__).resolve().parents[1] / ".pytest_cache" / "mgslam-cache"
os.environ["MGSLAM_CACHE"] = str(CACHE)

TEST_SEED = 0
RUN_FRAMES = 20  # frames of the tracked run folder (320x240, the built-in loop's start)


@pytest.fixture(autouse=True)
def _seed_everything() -> None:
    """The global generators of random, numpy and torch (where imported) start alike each test."""
    random.seed(TEST_SEED)
    np.random.seed(TEST_SEED)
    torch = sys.modules.get("torch")
    if torch is not None:
        torch.manual_seed(TEST_SEED)


@functools.cache
def _room_path(lap: int, rate: float) -> Trajectory:
    return camera_path("loop", lap, rate, 0)


def room_frames(
    indices: list[int] | range,
    width: int = 160,
    height: int = 120,
    lap: int = 400,
    rate: float = 15.0,
) -> FrameList:
    """Frames of the built-in room at these positions of its loop path (``lap`` poses a lap).

    The frames are numbered and stamped in the order given; the ground truth goes with them.
    """
    intrinsics = synthetic_intrinsics(width, height)
    poses = _room_path(lap, rate).poses[list(indices)]
    scene = build_scene(0)
    frames = [
        Frame(k, k / rate, render_view(scene, pose, intrinsics)[0], intrinsics)
        for k, pose in enumerate(poses)
    ]
    return FrameList(frames, Trajectory(np.arange(len(frames)) / rate, poses))


@pytest.fixture(scope="session")
def room() -> Callable[..., FrameList]:
    """``room(indices, width=160, height=120, lap=400, rate=15.0)``: see ``room_frames``."""
    return room_frames


@pytest.fixture(scope="session")
def synthetic_run_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A run folder of the first RUN_FRAMES frames of the built-in loop at 320x240, tracking only.

    Its frames are PNG files beside it (``rgb/``), so commands that reopen them work.
    """
    from mgslam.config import load_config
    from mgslam.slam import run_slam

    base = tmp_path_factory.mktemp("synthetic-run")
    intrinsics = synthetic_intrinsics(320, 240)
    path = _room_path(400, 15.0).subset(np.arange(RUN_FRAMES))
    scene = build_scene(0)
    images = base / "rgb"
    images.mkdir()
    frames = []
    for i, (t, pose) in enumerate(zip(path.timestamps, path.poses, strict=True)):
        rgb = render_view(scene, pose, intrinsics)[0]
        file = images / f"{i:04d}.png"
        cv2.imwrite(str(file), rgb[:, :, ::-1])
        frames.append(Frame(i, float(t), rgb, intrinsics, pose, str(file)))
    config = load_config(
        "synthetic", overrides=[{"loop": {"enabled": False}, "mapping": {"enabled": False}}]
    )
    out = base / "run"
    run_slam(FrameList(frames, path, "synthetic-inspect"), config, out, progress=False)
    return out
