"""Speed as a ratio to a fixed classical workload timed beside it, so that the machine's drift
cancels: reference, ours, reference, ours, ..., reference; each run of ours is divided by the
mean of the reference runs just before and after it.

The reference is a plain two-view front-end per frame: decode the image, Shi-Tomasi corners
of the previous frame, pyramidal Lucas-Kanade into this one, essential-matrix RANSAC. Ours is
the whole ``mgslam run`` process (imports, reading, tracking, writing), from which also comes the
start-up time: process start to the first tracked frame (``first_frame_at`` in summary.json).
"""

from __future__ import annotations

import json
import statistics
import subprocess
import sys
import tempfile
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from mgslam.data.folder import image_files
from mgslam.errors import MgslamError

REFERENCE_CORNERS = 300


@dataclass
class SpeedPair:
    """One run of ours between two reference runs (frames per second each)."""

    ours_fps: float
    reference_fps: tuple[float, float]
    startup_s: float | None
    ate_m: float | None

    @property
    def ratio(self) -> float:
        return self.ours_fps / float(np.mean(self.reference_fps))


def reference_images(sequence: Path) -> list[Path]:
    """The colour frames of a TUM-layout ``sequence`` (``rgb/``) or of an image folder."""
    folder = sequence / "rgb" if (sequence / "rgb").is_dir() else sequence
    files = image_files(folder) if folder.is_dir() else []
    if len(files) < 2:
        raise MgslamError("no image frames for the speed reference", folder)
    return files


def reference_fps(images: Sequence[Path]) -> float:
    """Frames per second of the classical reference workload over ``images``."""
    start = time.perf_counter()
    previous = None
    for path in images:
        grey = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE)
        if grey is None:
            raise MgslamError("cannot read image", path)
        if previous is not None:
            corners = cv2.goodFeaturesToTrack(previous, REFERENCE_CORNERS, 0.01, 8)
            if corners is not None and len(corners) >= 8:
                moved, status, _ = cv2.calcOpticalFlowPyrLK(previous, grey, corners, None)
                ok = status.reshape(-1) == 1
                if ok.sum() >= 8:
                    cv2.findEssentialMat(
                        corners[ok],
                        moved[ok],
                        focal=500.0,
                        pp=(grey.shape[1] / 2, grey.shape[0] / 2),
                    )
        previous = grey
    return len(images) / (time.perf_counter() - start)


def ours_fps(sequence: Path, extra: Sequence[str]) -> tuple[float, float | None, float | None]:
    """Whole-process frames per second of ``mgslam run sequence --no-map --quiet extra``, the
    start-up time (s) and the ATE (m) where the sequence has ground truth."""
    with tempfile.TemporaryDirectory(prefix="mgslam-speed-") as tmp:
        out = Path(tmp) / "run"
        command = [sys.executable, "-m", "mgslam", "run", str(sequence), "--no-map", "--quiet"]
        command += ["--out", str(out), *extra]
        started = time.time()
        done = subprocess.run(command, capture_output=True, text=True)
        wall = time.time() - started
        if done.returncode != 0:
            tail = (done.stderr.strip().splitlines() or ["no output"])[-1]
            raise MgslamError(f"mgslam run failed ({done.returncode}): {tail}", sequence)
        summary = json.loads((out / "summary.json").read_text())
    first = summary.get("first_frame_at")
    ate = (summary.get("ate") or {}).get("ate.rmse")
    return summary["frames"] / wall, (first - started) if first else None, ate


def interleaved(sequence: Path, pairs: int, extra: Sequence[str]) -> list[SpeedPair]:
    """``pairs`` runs of ours, each between two reference runs (one shared between pairs)."""
    images = reference_images(sequence)
    before = reference_fps(images)
    result = []
    for _ in range(pairs):
        fps, startup, ate = ours_fps(sequence, extra)
        after = reference_fps(images)
        result.append(SpeedPair(fps, (before, after), startup, ate))
        before = after
    return result


def summarize(pairs: Sequence[SpeedPair]) -> dict[str, float | None]:
    """Medians over the pairs: ratio, our fps, reference fps, start-up seconds."""
    startups = [p.startup_s for p in pairs if p.startup_s is not None]
    return {
        "ratio": statistics.median(p.ratio for p in pairs),
        "ours_fps": statistics.median(p.ours_fps for p in pairs),
        "reference_fps": statistics.median(float(np.mean(p.reference_fps)) for p in pairs),
        "startup_s": statistics.median(startups) if startups else None,
    }
