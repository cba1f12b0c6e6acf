"""The SLAM job as a library call: read frames, track, optimize, write the run folder."""

from __future__ import annotations

import resource
import signal
import sys
import threading
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from tqdm import tqdm

from mgslam.atomic import write_json
from mgslam.backend.snapshot import save_snapshot
from mgslam.backend.solvers import make_backend
from mgslam.config import Config
from mgslam.data.base import SequenceReader, select_frames
from mgslam.data.prefetch import Prefetcher
from mgslam.errors import MgslamError
from mgslam.frontend.flow import make_flow
from mgslam.frontend.tracker import KeyframeListener, Tracker
from mgslam.pipeline import make_sampler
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
    data, front, back = config["data"], config["frontend"], config["backend"]
    backend = make_backend(back["kind"], back)
    mapper = None
    if config["mapping"]["enabled"]:
        from mgslam.mapping.mapper import Mapper

        mapper = Mapper(config["mapping"], reader.intrinsics, seed=config["run"]["seed"])
    tracker = Tracker(
        front,
        reader.intrinsics,
        backend,
        make_flow(config["flow"]),
        make_sampler(front["sampler"], front["border"], config["run"]["seed"], mapper),
        huber=back["huber"],
        depth_prior_rel=back["depth_prior_sigma"],
        pose_prior_sigma=back["pose_prior_sigma"],
        scale_prior_sigma=back["scale_prior_sigma"],
    )
    if mapper is not None:
        tracker.keyframe_listeners.append(mapper.listener)
    closer = None
    if config["loop"]["enabled"]:
        from mgslam.loop.closer import LoopCloser

        closer = LoopCloser(config["loop"], reader.intrinsics)
        tracker.keyframe_listeners.append(closer.on_keyframe)
    tracker.keyframe_listeners.extend(listeners)
    _pin_threads_and_seed(config["run"]["threads"], config["run"]["seed"])
    total = len(reader)
    expected = len(range(0, total, max(data["stride"], 1)))
    if data["max_frames"]:
        expected = min(expected, data["max_frames"])
    frames = Prefetcher(select_frames(reader, data["stride"], data["max_frames"]))
    # reading ahead waits while the patch flow runs on both cores (measured, 200 frames: 4 to 5 %
    # more frames/s on fr1/xyz and the loop room; the coarse alignment 3.8 against 5.4 ms)
    tracker.on_flow_done = frames.release
    started = time.perf_counter()
    read_time = 0.0
    processed = 0
    bar = tqdm(total=expected, unit="frame", desc="tracking", disable=not progress, file=sys.stderr)
    interrupted = False
    failure: Exception | None = None
    stop = _DeferredInterrupt()
    try:
        while not stop.requested:
            t = time.perf_counter()
            frames.hold()
            frame = next(frames, None)
            read_time += time.perf_counter() - t
            if frame is None:
                break
            tracker.process(frame)
            frames.release()
            processed += 1
            bar.update(1)
            if processed % CHECKPOINT_FRAMES == 0:
                _checkpoint(tracker, out_dir)
            if processed % 10 == 0:
                bar.set_postfix(
                    kf=len(tracker.keyframes),
                    fps=f"{processed / (time.perf_counter() - started):.1f}",
                )
        interrupted = stop.requested
    except KeyboardInterrupt:
        interrupted = True
    except Exception as exc:  # a bad frame mid-run (or a bug): write what was tracked, then fail
        interrupted = True
        failure = exc
    finally:
        frames.close()
        stop.restore()
        bar.close()
    if tracker.initialized:
        tracker.finish()
    if closer is not None:
        if failure is None:
            closer.finish(tracker if tracker.initialized else None)  # the last loops, then poses
        else:  # no more optimization after an error: the outputs keep what was tracked
            closer.close()
    elapsed = time.perf_counter() - started
    if processed == 0:
        raise failure or MgslamError("empty sequence: no frames to track", reader.root)
    mapping = None
    if mapper is not None:
        from mgslam.mapping.mapper import finish_map

        mapping = finish_map(mapper, tracker, out_dir, refine=not interrupted, progress=progress)
    empty = Trajectory(np.zeros(0), np.zeros((0, 4, 4)))
    if tracker.initialized:
        trajectory, keyframes = tracker.trajectory(), tracker.keyframe_trajectory()
        trajectory, not_finite = _finite_poses(trajectory, tracker)
        keyframes = _finite_poses(keyframes)[0]
        tracker.stats.lost.extend(f for f in not_finite if f not in tracker.stats.lost)
    else:
        trajectory = keyframes = empty
    if not tracker.initialized and failure is None:
        print(
            f"warning: tracking never initialized in {processed} frames: the camera did not move "
            f"enough (median parallax below {front['init_min_parallax']} px); no poses written",
            file=sys.stderr,
        )
    write_tum(out_dir / "trajectory.tum", trajectory)
    write_tum(out_dir / "keyframes.tum", keyframes)
    save_snapshot(out_dir / "graph.npz", tracker)
    timings = dict(tracker.stats.timings)
    timings["read"] = read_time
    updates = [s.seconds for s in backend.history]
    summary: dict[str, Any] = {
        "sequence": reader.name,
        "dataset": reader.kind,
        "backend": back["kind"],
        "flow": config["flow"]["kind"],
        "frames": processed,
        "initialized": tracker.initialized,
        "frames_with_pose": len(trajectory),
        "keyframes": len(keyframes),
        "lost_frames": tracker.stats.lost
        if tracker.initialized
        else sorted(set(tracker.stats.lost) | {r.frame for r in tracker.records}),
        "segments": tracker.stats.segments,
        "segment_depths": tracker.stats.segment_depths,
        "relocated_frames": tracker.stats.relocated,
        "joins": tracker.stats.joins,
        "interrupted": interrupted,
        "skipped_frames": list(getattr(reader, "skipped", [])),
        "variables": backend.num_variables(),
        "factors": backend.num_factors(),
        "edges": int(sum(len(e.patches) for e in tracker.graph.edges.values())),
        "solver_recoveries": backend.recoveries,
        "loops": [],
        "time_s": elapsed,
        "fps": processed / elapsed if elapsed > 0 else 0.0,
        "time_per_stage_s": timings,
        "backend_update_ms": {
            "median": float(np.median(updates) * 1e3) if updates else 0.0,
            "max": float(np.max(updates) * 1e3) if updates else 0.0,
            "count": len(updates),
        },
        "peak_memory_mb": peak_memory_mb(),
        "config": config.to_dict(),
    }
    summary["input"] = {
        "path": str(Path(reader.root).resolve()),
        "kind": reader.kind,
        "width": reader.intrinsics.width,
        "height": reader.intrinsics.height,
        "stride": data["stride"],
        "max_frames": data["max_frames"],
        "intrinsics": reader.intrinsics.vector.tolist(),
        **(source or {}),
    }
    if mapping is not None:
        summary["mapping"] = mapping
    gt = reader.ground_truth()
    if gt is not None and len(trajectory) >= 3:
        summary["ate"] = _evaluate(gt, trajectory, out_dir)
    if closer is not None:
        from mgslam.loop.index import INDEX_NAME

        closer.write_index(out_dir / INDEX_NAME, tracker if tracker.initialized else None)
        summary["loops"] = closer.loops
        summary["loop_detection"] = closer.stats()
    summary["lost_segments"] = _segments(summary["lost_frames"])
    if tracker.initialized and summary["lost_frames"] and failure is None:
        spans = ", ".join(f"{a}-{b}" if a != b else f"{a}" for a, b in summary["lost_segments"])
        print(
            f"warning: tracking lost in {len(summary['lost_frames'])} frames ({spans}): their "
            "poses follow the motion model until tracking resumes",
            file=sys.stderr,
        )
    if failure is not None:
        summary["error"] = f"{type(failure).__name__}: {failure}"
    write_json(out_dir / "summary.json", summary)
    if failure is not None:
        raise failure
    if interrupted:
        raise KeyboardInterrupt
    return RunResult(out_dir, trajectory, keyframes, summary)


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


def _evaluate(gt: Trajectory, est: Trajectory, out_dir: Path) -> dict[str, Any] | None:
    """ATE against ground truth and the trajectory plot; None when they cannot be associated."""
    from mgslam.eval.metrics import ate, evaluate
    from mgslam.eval.plot import plot_trajectories

    try:
        figures = evaluate(gt, est, align="sim3", max_diff=0.02)
        result = ate(gt, est, "sim3", 0.02)
    except MgslamError as exc:
        print(f"warning: no ATE: {exc}", file=sys.stderr)
        return None
    title = f"ATE RMSE {figures['ate.rmse']:.4f} m (Sim(3))"
    plot_trajectories(result.gt, result.est_aligned, out_dir / "trajectory.png", title)
    return figures
