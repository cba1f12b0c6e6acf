"""The SLAM job as a library call: read frames, track, optimize, write the run folder."""

from __future__ import annotations

import contextlib
import sys
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from tqdm import tqdm

from mgslam import interrupts
from mgslam.atomic import write_json
from mgslam.backend.snapshot import save_snapshot
from mgslam.config import Config
from mgslam.data.base import SequenceReader, check_skipped, select_frames
from mgslam.data.prefetch import Prefetcher
from mgslam.errors import MgslamError
from mgslam.frontend.flow import to_grey
from mgslam.frontend.rotation_only import RotationOnlyTracker
from mgslam.frontend.tracker import KeyframeListener, Tracker
from mgslam.pipeline import Pipeline, build_pipeline, needs_torch
from mgslam.run_summary import (  # noqa: F401 - peak_memory_mb: part of this module's API
    Tracking,
    input_record,
    peak_memory_mb,
    summary_figures,
)
from mgslam.runfolder import RunFolder
from mgslam.trajectory import Trajectory, write_tum

CHECKPOINT_FRAMES = 100  # a partial run is published every this many frames
CHECKPOINT_SECONDS = 5.0  # or after this many seconds, whichever comes first


@dataclass
class RunResult:
    """What a run produced."""

    out_dir: Path
    trajectory: Trajectory
    keyframes: Trajectory
    summary: dict[str, Any]


def run_slam(
    reader: SequenceReader,
    config: Config,
    out_dir: Path,
    progress: bool = True,
    source: dict[str, Any] | None = None,
    listeners: Sequence[KeyframeListener] = (),
    overwrite: bool = True,
) -> RunResult:
    """Track ``reader``'s frames with the configured backend and write the run folder.

    The folder is written as one unit (``mgslam.runfolder``): it holds the previous run, a
    checkpoint of this one (``"partial": true``, where it held no complete run) or this run
    complete; ``overwrite`` False refuses a folder that holds a run. Ctrl-C or SIGTERM keeps
    what was tracked (``mgslam.interrupts``). ``source`` (e.g. the calibration and ground-truth
    files given) is recorded with the input in the summary, so ``mgslam render`` and
    ``eval-map`` can open the frames again. ``listeners`` are called with every confirmed
    keyframe (a live viewer, for example).
    """
    with interrupts.handling() as stop, RunFolder(out_dir, overwrite) as folder:
        data = config["data"]
        _pin_threads_and_seed(config, config["run"]["threads"], config["run"]["seed"])
        parts = build_pipeline(
            config, reader.intrinsics, listeners, frame_rate=reader.frame_rate(data["stride"])
        )
        if parts.mapper is not None:
            stop.on_request(parts.mapper.halt.set)
        expected = len(range(0, len(reader), max(data["stride"], 1)))
        if data["max_frames"]:
            expected = min(expected, data["max_frames"])
        frames = Prefetcher(select_frames(reader, data["stride"], data["max_frames"]))
        # reading ahead waits while the patch flow runs on both cores (measured, 200 frames: 4 to
        # 5 % more frames/s on fr1/xyz and the loop room; the coarse alignment 3.8 against 5.4 ms)
        parts.tracker.on_flow_done = frames.release
        job = _Job(reader, config, parts, folder, source)
        with stop.during("tracking"):
            run = _track_frames(job, frames, expected, progress, stop)
        if run.processed == 0:
            raise run.failure or MgslamError("empty sequence: no frames to track", reader.root)
        mapping, aborted = _finish(job, run, stop, progress)
        run.interrupted = run.interrupted or stop.requested
        with stop.during("writing"):
            if aborted:  # a second interrupt: the trajectory as tracking left it
                result = _write_tracked(job, run, folder.staging)
            else:
                result = _write_outputs(job, run, mapping, folder.staging)
            folder.publish()
    result.out_dir = folder.target
    if run.failure is not None:
        raise run.failure
    if run.interrupted or stop.requested:  # (a signal while writing: nothing was cut)
        raise KeyboardInterrupt
    return result


@dataclass
class _Job:
    """What one run works with: input, config, pipeline and run folder."""

    reader: SequenceReader
    config: Config
    parts: Pipeline
    folder: RunFolder
    source: dict[str, Any] | None


def _finish(
    job: _Job, run: Tracking, stop: interrupts.Interrupts, progress: bool
) -> tuple[dict[str, Any] | None, bool]:
    """The last optimization, loops and map refinement; the mapping figures, and True where a
    second interrupt cut them short (then only the tracked trajectory is written)."""
    parts = job.parts
    try:
        with stop.during("finishing"):
            _finish_tracking(parts, run.failure is not None or run.interrupted)
            run.elapsed = time.perf_counter() - run.started  # time_s and fps: without the map
            if parts.mapper is None:
                return None, False
            from mgslam.mapping.outputs import finish_map

            refine = not (run.interrupted or stop.requested)
            return finish_map(
                parts.mapper, parts.tracker, job.folder.staging, refine=refine, progress=progress
            ), False
    except KeyboardInterrupt:
        run.interrupted = True
        if parts.closer is not None:
            with contextlib.suppress(Exception):
                parts.closer.close()
        return None, True


def _write_outputs(
    job: _Job, run: Tracking, mapping: dict[str, Any] | None, out_dir: Path
) -> RunResult:
    """Trajectories, snapshot, evaluation, loop index and summary.json into ``out_dir``."""
    reader, config, parts = job.reader, job.config, job.parts
    tracker = parts.tracker
    trajectory, keyframes, run.rotation_only = _final_trajectories(tracker, run.rotations)
    write_tum(out_dir / "trajectory.tum", trajectory)
    write_tum(out_dir / "keyframes.tum", keyframes)
    save_snapshot(out_dir / "graph.npz", tracker)
    summary = _tracked_summary(job, run, trajectory, keyframes)
    if mapping is not None:
        summary["mapping"] = mapping
    gt = reader.ground_truth()
    if gt is not None and len(trajectory) >= 3 and tracker.initialized:
        summary["ate"] = _evaluate(gt, trajectory, out_dir)
        summary["ate_keyframes"] = _evaluate(gt, keyframes) if len(keyframes) >= 3 else None
    if parts.closer is not None:
        summary.update(_loop_outputs(parts, out_dir))
    if run.failure is None:
        _warn_about_tracking(tracker, run, summary, config["frontend"]["init_min_parallax"])
    else:
        summary["error"] = f"{type(run.failure).__name__}: {run.failure}"
    write_json(out_dir / "summary.json", summary)
    return RunResult(out_dir, trajectory, keyframes, summary)


def _write_tracked(job: _Job, run: Tracking, out_dir: Path) -> RunResult:
    """The trajectories as tracking left them and summary.json (no snapshot, map or loops)."""
    assert run.tracked is not None
    trajectory, keyframes = run.tracked
    write_tum(out_dir / "trajectory.tum", trajectory)
    write_tum(out_dir / "keyframes.tum", keyframes)
    summary = _tracked_summary(job, run, trajectory, keyframes)
    summary["aborted"] = "interrupted again while finishing: trajectories only"
    write_json(out_dir / "summary.json", summary)
    return RunResult(out_dir, trajectory, keyframes, summary)


def _tracked_summary(
    job: _Job, run: Tracking, trajectory: Trajectory, keyframes: Trajectory
) -> dict[str, Any]:
    """summary.json's figures of the frames tracked so far (input, tracking, backend); the
    outputs add mapping, ATE and loops."""
    elapsed = run.elapsed if run.elapsed is not None else time.perf_counter() - run.started
    summary = summary_figures(
        job.reader, job.config, job.parts, run, elapsed, len(trajectory), len(keyframes)
    )
    summary["input"] = input_record(job.reader, job.config["data"], job.source)
    summary["lost_segments"] = _segments(summary["lost_frames"])
    return summary


def _tracked_poses(
    tracker: Tracker, rotations: RotationOnlyTracker
) -> tuple[Trajectory, Trajectory]:
    """The finite poses of every frame and keyframe so far (rotation-only before tracking
    initializes), without touching the tracker's state."""
    if not tracker.initialized:
        return rotations.trajectory(), _no_poses()
    return _finite_poses(tracker.trajectory())[0], _finite_poses(tracker.keyframe_trajectory())[0]


def _checkpoint(job: _Job, run: Tracking) -> None:
    """Publish the frames tracked so far as a partial run (where the target holds no run)."""
    trajectory, keyframes = _tracked_poses(job.parts.tracker, run.rotations)

    def write(folder: Path) -> None:
        write_tum(folder / "trajectory.tum", trajectory)
        write_tum(folder / "keyframes.tum", keyframes)
        summary = _tracked_summary(job, run, trajectory, keyframes)
        summary["partial"] = True
        write_json(folder / "summary.json", summary)

    job.folder.checkpoint(write)
    run.last_checkpoint = time.perf_counter()


def _warn_about_tracking(
    tracker: Tracker, run: Tracking, summary: dict[str, Any], min_parallax: float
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


def _finish_tracking(parts: Pipeline, cut_short: bool) -> None:
    """The tracker's last window, the loop closer's last loops, then the final pass over the
    dropped frames (neither after an error or an interrupt)."""
    tracker = parts.tracker
    if tracker.initialized:
        tracker.finish()
    if parts.closer is not None:
        if not cut_short:  # the last loops, then poses
            parts.closer.finish(tracker if tracker.initialized else None)
        else:  # no more loop search: the outputs keep what was tracked
            parts.closer.close()
    if tracker.initialized and not cut_short:
        tracker.refine_nonkeyframes()


def _loop_outputs(parts: Pipeline, out_dir: Path) -> dict[str, Any]:
    """Write the keyframe index; the loops and detection figures for the summary."""
    from mgslam.loop.index import INDEX_NAME

    tracker = parts.tracker
    parts.closer.write_index(out_dir / INDEX_NAME, tracker if tracker.initialized else None)
    return {"loops": parts.closer.loops, "loop_detection": parts.closer.stats()}


def _track_frames(
    job: _Job, frames: Prefetcher, expected: int, progress: bool, stop: interrupts.Interrupts
) -> Tracking:
    """Feed ``frames`` to the tracker until they end, an interrupt, or an error (kept, not
    raised); a checkpoint after the first frame, then every CHECKPOINT_FRAMES frames or
    CHECKPOINT_SECONDS, whichever comes first."""
    tracker = job.parts.tracker
    run = Tracking(started=time.perf_counter(), rotations=RotationOnlyTracker(tracker.intrinsics.K))
    bar = tqdm(total=expected, unit="frame", desc="tracking", disable=not progress, file=sys.stderr)
    share = float(job.config["data"]["max_skipped"])
    try:
        ended = False
        while not stop.requested:
            t = time.perf_counter()
            frames.hold()
            frame = next(frames, None)
            run.read_time += time.perf_counter() - t
            if frame is None:
                ended = True
                break
            if not tracker.initialized:
                run.rotations.add(frame.index, frame.timestamp, to_grey(frame.image))
            tracker.process(frame)
            frames.release()
            run.processed += 1
            if run.processed == 1:
                run.first_frame_at = time.time()
            bar.update(1)
            since = time.perf_counter() - run.last_checkpoint
            if (
                run.processed == 1
                or run.processed % CHECKPOINT_FRAMES == 0
                or since >= CHECKPOINT_SECONDS
            ):
                _checkpoint(job, run)
            if run.processed % 10 == 0:
                bar.set_postfix(
                    kf=len(tracker.keyframes),
                    fps=f"{run.processed / (time.perf_counter() - run.started):.1f}",
                )
            check_skipped(job.reader, run.processed, share, final=False)
        if ended:
            check_skipped(job.reader, run.processed, share, final=True)
        run.interrupted = stop.requested
    except KeyboardInterrupt:
        run.interrupted = True
    except Exception as exc:  # a bad frame mid-run (or a bug): write what was tracked, then fail
        run.interrupted = True
        run.failure = exc
    finally:
        frames.close()
        bar.close()
    if run.processed:
        run.tracked = _tracked_poses(tracker, run.rotations)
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


def _pin_threads_and_seed(config: Config, threads: int, seed: int) -> None:
    """``run.threads`` > 0 pins OpenCV and torch to that many threads, before any part of the
    pipeline starts a thread (torch is imported here where a part runs on it, so no worker
    thread is importing it meanwhile); OpenCV's RANSAC generator restarts from ``seed`` so runs
    in one process repeat. numpy's BLAS reads OMP_NUM_THREADS/OPENBLAS_NUM_THREADS at import:
    set those in the environment."""
    import cv2

    cv2.setRNGSeed(int(seed))
    if threads > 0:
        cv2.setNumThreads(int(threads))
        if needs_torch(config) or "torch" in sys.modules:
            import torch

            torch.set_num_threads(int(threads))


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
