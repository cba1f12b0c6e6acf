"""The figures of a run's ``summary.json``: how the frame loop went, input, tracking, backend."""

from __future__ import annotations

import resource
import sys
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from mgslam.config import Config
from mgslam.data.base import SequenceReader, skipped_frames
from mgslam.frontend.rotation_only import RotationOnlyTracker
from mgslam.frontend.tracker import Tracker
from mgslam.pipeline import Pipeline
from mgslam.trajectory import Trajectory


def peak_memory_mb() -> float:
    """Peak resident memory of this process in MiB."""
    usage = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    return usage / 1024.0 if sys.platform != "darwin" else usage / 2**20


@dataclass
class Tracking:
    """How the frame loop went: frames tracked, time spent reading, how it ended."""

    started: float
    rotations: RotationOnlyTracker  # the frames until tracking initializes
    processed: int = 0
    read_time: float = 0.0
    first_frame_at: float | None = None  # Unix time the first frame was tracked (start-up)
    interrupted: bool = False
    failure: Exception | None = None
    rotation_only: list[int] = field(default_factory=list)  # frames posed by rotation alone
    last_checkpoint: float = 0.0  # perf_counter of the last checkpoint
    tracked: tuple[Trajectory, Trajectory] | None = None  # the poses when tracking ended
    elapsed: float | None = None  # s from the first frame to the end of tracking


def lost_frames(tracker: Tracker, rotations: RotationOnlyTracker) -> list[int]:
    """Frames without a tracked pose: those the tracker lost; before any initialization every
    frame, or (rotation-only poses) those whose rotation came from no homography."""
    if tracker.initialized:
        return tracker.stats.lost
    if rotations.frames:
        return list(rotations.unmatched)
    return sorted(set(tracker.stats.lost) | {r.frame for r in tracker.records})


def summary_figures(
    reader: SequenceReader,
    config: Config,
    parts: Pipeline,
    run: Tracking,
    elapsed: float,
    posed: int,
    keyframes: int,
) -> dict[str, Any]:
    """The run's summary.json figures (input, mapping, ATE and loops are added after)."""
    tracker, backend = parts.tracker, parts.backend
    timings = dict(tracker.stats.timings)
    timings["read"] = run.read_time
    updates = [s.seconds for s in backend.history]
    return {
        "sequence": reader.name,
        "dataset": reader.kind,
        "backend": config["backend"]["kind"],
        "flow": config["flow"]["kind"],
        "frames": run.processed,
        "initialized": tracker.initialized,
        "rotation_only": not tracker.initialized and posed > 0,
        "rotation_only_frames": run.rotation_only,
        "frames_with_pose": posed,
        "keyframes": keyframes,
        "nonkeyframes_refined": len(tracker.nonkeyframes.refined),
        "window_frames": {"optimization": tracker.window, "patch_lifetime": tracker.lifetime},
        "lost_frames": lost_frames(tracker, run.rotations),
        "segments": tracker.stats.segments,
        "segment_depths": tracker.stats.segment_depths,
        "relocated_frames": tracker.stats.relocated,
        "joins": tracker.stats.joins,
        "interrupted": run.interrupted,
        "skipped_frames": skipped_frames(reader),
        "variables": backend.num_variables(),
        "factors": backend.num_factors(),
        "edges": int(sum(len(e.patches) for e in tracker.graph.edges.values())),
        "solver_recoveries": backend.recoveries,
        "loops": [],
        "time_s": elapsed,
        "first_frame_at": run.first_frame_at,
        "fps": run.processed / elapsed if elapsed > 0 else 0.0,
        "time_per_stage_s": timings,
        "backend_update_ms": {
            "median": float(np.median(updates) * 1e3) if updates else 0.0,
            "max": float(np.max(updates) * 1e3) if updates else 0.0,
            "count": len(updates),
        },
        "peak_memory_mb": peak_memory_mb(),
        "config": config.to_dict(),
    }


def input_record(
    reader: SequenceReader, data: Any, source: dict[str, Any] | None
) -> dict[str, Any]:
    """What ``mgslam render`` and ``eval-map`` need to open the frames again."""
    return {
        "path": str(Path(reader.root).resolve()),
        "kind": reader.kind,
        "width": reader.intrinsics.width,
        "height": reader.intrinsics.height,
        "stride": data["stride"],
        "max_frames": data["max_frames"],
        "intrinsics": reader.intrinsics.vector.tolist(),
        **(source or {}),
    }
