"""The SLAM job as a library call: read frames, track, optimize, write the run folder."""

from __future__ import annotations

import resource
import signal
import sys
import threading
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from tqdm import tqdm

from mgslam.atomic import write_json
from mgslam.backend.snapshot import save_snapshot
from mgslam.config import Config
from mgslam.data.base import SequenceReader, select_frames
from mgslam.data.prefetch import Prefetcher
from mgslam.errors import MgslamError
from mgslam.frontend.flow import to_grey
from mgslam.frontend.rotation_only import RotationOnlyTracker
from mgslam.frontend.tracker import KeyframeListener, Tracker
from mgslam.pipeline import Pipeline, build_pipeline
from mgslam.trajectory import Trajectory, write_tum

CHECKPOINT_FRAMES = 100  # the trajectory so far is rewritten every this many frames


@dataclass
class RunResult:
    """What a run produced."""

    out_dir: Path
    trajectory: Trajectory
    keyframes: Trajectory
    summary: dict[str, Any]


def peak_memory_mb() -> float:
    """Peak resident memory of this process in MiB."""
    usage = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    return usage / 1024.0 if sys.platform != "darwin" else usage / 2**20


def run_slam(
    reader: SequenceReader,
    config: Config,
    out_dir: Path,
    progress: bool = True,
    source: dict[str, Any] | None = None,
    listeners: Sequence[KeyframeListener] = (),
) -> RunResult:
    """Track ``reader``'s frames with the configured backend and write the run folder.

    ``source`` (e.g. the calibration and ground-truth files given) is recorded with the input in
    the summary, so ``mgslam render`` and ``eval-map`` can open the frames again. ``listeners``
    are called with every confirmed keyframe (a live viewer, for example).
    """
    out_dir.mkdir(parents=True, exist_ok=True)
    data = config["data"]
    parts = build_pipeline(
        config, reader.intrinsics, listeners, frame_rate=reader.frame_rate(data["stride"])
    )
    tracker = parts.tracker
    _pin_threads_and_seed(config["run"]["threads"], config["run"]["seed"])
    expected = len(range(0, len(reader), max(data["stride"], 1)))
    if data["max_frames"]:
        expected = min(expected, data["max_frames"])
    frames = Prefetcher(select_frames(reader, data["stride"], data["max_frames"]))
    # reading ahead waits while the patch flow runs on both cores (measured, 200 frames: 4 to 5 %
    # more frames/s on fr1/xyz and the loop room; the coarse alignment 3.8 against 5.4 ms)
    tracker.on_flow_done = frames.release
    run = _track_frames(tracker, frames, out_dir, expected, progress)
    _finish_tracking(parts, run.failure)
    elapsed = time.perf_counter() - run.started
    if run.processed == 0:
        raise run.failure or MgslamError("empty sequence: no frames to track", reader.root)
    mapping = None
    if parts.mapper is not None:
        from mgslam.mapping.outputs import finish_map

        mapping = finish_map(
            parts.mapper, tracker, out_dir, refine=not run.interrupted, progress=progress
        )
    trajectory, keyframes, run.rotation_only = _final_trajectories(tracker, run.rotations)
    write_tum(out_dir / "trajectory.tum", trajectory)
    write_tum(out_dir / "keyframes.tum", keyframes)
    save_snapshot(out_dir / "graph.npz", tracker)
    summary = _summary(reader, config, parts, run, elapsed, len(trajectory), len(keyframes))
    summary["input"] = _input_record(reader, data, source)
    if mapping is not None:
        summary["mapping"] = mapping
    gt = reader.ground_truth()
    if gt is not None and len(trajectory) >= 3 and tracker.initialized:
        summary["ate"] = _evaluate(gt, trajectory, out_dir)
        summary["ate_keyframes"] = _evaluate(gt, keyframes) if len(keyframes) >= 3 else None
    if parts.closer is not None:
        summary.update(_loop_outputs(parts, out_dir))
    summary["lost_segments"] = _segments(summary["lost_frames"])
    if run.failure is None:
        _warn_about_tracking(tracker, run, summary, config["frontend"]["init_min_parallax"])
    else:
        summary["error"] = f"{type(run.failure).__name__}: {run.failure}"
    write_json(out_dir / "summary.json", summary)
    if run.failure is not None:
        raise run.failure
    if run.interrupted:
        raise KeyboardInterrupt
    return RunResult(out_dir, trajectory, keyframes, summary)


def _warn_about_tracking(
    tracker: Tracker, run: _Tracking, summary: dict[str, Any], min_parallax: float
) -> None:
    """One line each: tracking never initialized, frames before it posed by rotation, losses."""
    if not tracker.initialized:
        print(
            f"warning: tracking never initialized in {run.processed} frames: the camera did not "
            f"move enough (median parallax below {min_parallax} px, or a turn of the camera "
            "explains it); "
            + (
                "poses are rotation only (from frame-to-frame homographies; the translation is "
                "unobservable and stays zero)"
                if summary["frames_with_pose"]
                else "no poses written"
            ),
            file=sys.stderr,
        )
    if tracker.initialized and run.rotation_only:
        print(
            f"warning: frames {_spans(run.rotation_only)} came before tracking initialized (too "
            "little parallax): posed by rotation alone (frame-to-frame homographies), at the "
            "first keyframe's position",
            file=sys.stderr,
        )
    if tracker.initialized and summary["lost_frames"]:
        print(
            f"warning: tracking lost in {len(summary['lost_frames'])} frames "
            f"({_spans(summary['lost_frames'])}): their poses follow the motion model until "
            "tracking resumes",
            file=sys.stderr,
        )


def _finish_tracking(parts: Pipeline, failure: Exception | None) -> None:
    """The tracker's last window, the loop closer's last loops, then the final pass over the
    dropped frames (neither after an error)."""
    tracker = parts.tracker
    if tracker.initialized:
        tracker.finish()
    if parts.closer is not None:
        if failure is None:  # the last loops, then poses
            parts.closer.finish(tracker if tracker.initialized else None)
        else:  # no more optimization after an error: the outputs keep what was tracked
            parts.closer.close()
    if tracker.initialized and failure is None:
        tracker.refine_nonkeyframes()


def _loop_outputs(parts: Pipeline, out_dir: Path) -> dict[str, Any]:
    """Write the keyframe index; the loops and detection figures for the summary."""
    from mgslam.loop.index import INDEX_NAME

    tracker = parts.tracker
    parts.closer.write_index(out_dir / INDEX_NAME, tracker if tracker.initialized else None)
    return {"loops": parts.closer.loops, "loop_detection": parts.closer.stats()}


@dataclass
class _Tracking:
    """How the frame loop went: frames tracked, time spent reading, how it ended."""

    started: float
    rotations: RotationOnlyTracker  # the frames until tracking initializes
    processed: int = 0
    read_time: float = 0.0
    first_frame_at: float | None = None  # Unix time the first frame was tracked (start-up)
    interrupted: bool = False
    failure: Exception | None = None
    rotation_only: list[int] = field(default_factory=list)  # frames posed by rotation alone


def _track_frames(
    tracker: Tracker, frames: Prefetcher, out_dir: Path, expected: int, progress: bool
) -> _Tracking:
    """Feed ``frames`` to ``tracker`` until they end, Ctrl-C, or an error (kept, not raised)."""
    run = _Tracking(
        started=time.perf_counter(), rotations=RotationOnlyTracker(tracker.intrinsics.K)
    )
    bar = tqdm(total=expected, unit="frame", desc="tracking", disable=not progress, file=sys.stderr)
    stop = _DeferredInterrupt()
    try:
        while not stop.requested:
            t = time.perf_counter()
            frames.hold()
            frame = next(frames, None)
            run.read_time += time.perf_counter() - t
            if frame is None:
                break
            if not tracker.initialized:
                run.rotations.add(frame.index, frame.timestamp, to_grey(frame.image))
            tracker.process(frame)
            frames.release()
            run.processed += 1
            if run.processed == 1:
                run.first_frame_at = time.time()
            bar.update(1)
            if run.processed % CHECKPOINT_FRAMES == 0:
                _checkpoint(tracker, out_dir)
            if run.processed % 10 == 0:
                bar.set_postfix(
                    kf=len(tracker.keyframes),
                    fps=f"{run.processed / (time.perf_counter() - run.started):.1f}",
                )
        run.interrupted = stop.requested
    except KeyboardInterrupt:
        run.interrupted = True
    except Exception as exc:  # a bad frame mid-run (or a bug): write what was tracked, then fail
        run.interrupted = True
        run.failure = exc
    finally:
        frames.close()
        stop.restore()
        bar.close()
    return run


def _final_trajectories(
    tracker: Tracker, rotations: RotationOnlyTracker
) -> tuple[Trajectory, Trajectory, list[int]]:
    """Every frame's and the keyframes' finite poses, and the frames posed by rotation alone: a
    run that never initialized has only those and no keyframes; in one that did, the frames
    before its first keyframe are turned about that keyframe's position.

    Frames whose pose is not finite are dropped and counted as lost; frames posed by rotation
    alone are not lost unless no homography gave their rotation.
    """
    if not tracker.initialized:
        return rotations.trajectory(), _no_poses(), list(rotations.frames)
    trajectory, keyframes = tracker.trajectory(), tracker.keyframe_trajectory()
    trajectory, not_finite = _finite_poses(trajectory, tracker)
    keyframes = _finite_poses(keyframes)[0]
    tracker.stats.lost.extend(f for f in not_finite if f not in tracker.stats.lost)
    early = _before_first_keyframe(tracker, rotations, trajectory)
    if not len(early):
        return trajectory, keyframes, []
    frames = rotations.frames[: len(early)]
    posed = set(frames) - set(rotations.unmatched)
    tracker.stats.lost[:] = [f for f in tracker.stats.lost if f not in posed]
    stamps = np.concatenate([early.timestamps, trajectory.timestamps])
    order = np.argsort(stamps, kind="stable")
    poses = np.concatenate([early.poses, trajectory.poses])[order]
    return Trajectory(stamps[order], poses), keyframes, frames


def _no_poses() -> Trajectory:
    return Trajectory(np.zeros(0), np.zeros((0, 4, 4)))


def _before_first_keyframe(
    tracker: Tracker, rotations: RotationOnlyTracker, trajectory: Trajectory
) -> Trajectory:
    """Rotation-only poses of the frames before the first segment's first keyframe, at its
    final pose (none where that frame has no finite pose or nothing came before it)."""
    first = tracker.stats.segments[0]
    if first not in rotations.frames:
        return _no_poses()
    stamp = rotations.stamps[rotations.frames.index(first)]
    at = np.nonzero(trajectory.timestamps == stamp)[0]
    if not len(at):
        return _no_poses()
    return rotations.anchored(first, trajectory.poses[at[0]])


def _lost_frames(tracker: Tracker, rotations: RotationOnlyTracker) -> list[int]:
    """Frames without a tracked pose: those the tracker lost; before any initialization every
    frame, or (rotation-only poses) those whose rotation came from no homography."""
    if tracker.initialized:
        return tracker.stats.lost
    if rotations.frames:
        return list(rotations.unmatched)
    return sorted(set(tracker.stats.lost) | {r.frame for r in tracker.records})


def _summary(
    reader: SequenceReader,
    config: Config,
    parts: Pipeline,
    run: _Tracking,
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
        "lost_frames": _lost_frames(tracker, run.rotations),
        "segments": tracker.stats.segments,
        "segment_depths": tracker.stats.segment_depths,
        "relocated_frames": tracker.stats.relocated,
        "joins": tracker.stats.joins,
        "interrupted": run.interrupted,
        "skipped_frames": list(getattr(reader, "skipped", [])),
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


def _input_record(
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


def _pin_threads_and_seed(threads: int, seed: int) -> None:
    """``run.threads`` > 0 pins OpenCV (and torch, where loaded) to that many threads; OpenCV's
    RANSAC generator restarts from ``seed`` so runs in one process repeat. numpy's BLAS reads
    OMP_NUM_THREADS/OPENBLAS_NUM_THREADS at import: set those in the environment."""
    import cv2

    cv2.setRNGSeed(int(seed))
    if threads > 0:
        cv2.setNumThreads(int(threads))
        if "torch" in sys.modules:
            sys.modules["torch"].set_num_threads(int(threads))


class _DeferredInterrupt:
    """Ctrl-C while tracking ends the run after the current frame (so the tracker's state stays
    consistent and the outputs can be written); a second Ctrl-C interrupts at once."""

    def __init__(self) -> None:
        self.requested = False
        self._previous: Any = None
        if threading.current_thread() is threading.main_thread():
            self._previous = signal.signal(signal.SIGINT, self._handle)

    def _handle(self, signum: int, frame: Any) -> None:
        if self.requested:
            raise KeyboardInterrupt
        self.requested = True
        print("\ninterrupt: stopping after this frame (Ctrl-C again to abort)", file=sys.stderr)

    def restore(self) -> None:
        if self._previous is not None:
            signal.signal(signal.SIGINT, self._previous)
            self._previous = None


def _checkpoint(tracker: Tracker, out_dir: Path) -> None:
    """The trajectory so far, written atomically (what a killed run leaves behind)."""
    if tracker.initialized:
        write_tum(out_dir / "trajectory.tum", _finite_poses(tracker.trajectory())[0])


def _finite_poses(
    trajectory: Trajectory, tracker: Tracker | None = None
) -> tuple[Trajectory, list[int]]:
    """``trajectory`` without non-finite poses, and the frames (of ``tracker.records``) dropped."""
    ok = np.all(np.isfinite(trajectory.poses.reshape(len(trajectory), -1)), axis=1)
    if ok.all():
        return trajectory, []
    dropped = [] if tracker is None else [tracker.records[i].frame for i in np.nonzero(~ok)[0]]
    return trajectory.subset(np.nonzero(ok)[0]), dropped


def _segments(frames: list[int]) -> list[list[int]]:
    """Runs of consecutive frame indices as [first, last] pairs."""
    runs: list[list[int]] = []
    for f in sorted(set(frames)):
        if runs and f == runs[-1][1] + 1:
            runs[-1][1] = f
        else:
            runs.append([f, f])
    return runs


def _spans(frames: list[int]) -> str:
    """Frame indices as runs: '0-31, 40'."""
    return ", ".join(f"{a}-{b}" if a != b else f"{a}" for a, b in _segments(frames))


def _evaluate(
    gt: Trajectory, est: Trajectory, out_dir: Path | None = None
) -> dict[str, Any] | None:
    """ATE and RPE (1 frame) against ground truth and, given ``out_dir``, the trajectory plot;
    None when they cannot be associated."""
    from mgslam.eval.metrics import ate, evaluate
    from mgslam.eval.plot import plot_trajectories

    try:
        figures = evaluate(gt, est, align="sim3", max_diff=0.02)
        result = None if out_dir is None else ate(gt, est, "sim3", 0.02)
    except MgslamError as exc:
        print(f"warning: no ATE: {exc}", file=sys.stderr)
        return None
    if out_dir is None or result is None:
        return figures
    title = f"ATE RMSE {figures['ate.rmse']:.4f} m (Sim(3))"
    plot_trajectories(result.gt, result.est_aligned, out_dir / "trajectory.png", title)
    return figures
