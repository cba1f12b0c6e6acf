"""The SLAM job as a library call: read frames, track, optimize, write the run folder."""

from __future__ import annotations

import resource
import sys
import time
from collections.abc import Iterable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from tqdm import tqdm

from mgslam.atomic import write_json
from mgslam.backend.snapshot import save_snapshot
from mgslam.backend.solvers import make_backend
from mgslam.config import Config
from mgslam.data.base import SequenceReader
from mgslam.data.frame import Frame
from mgslam.errors import MgslamError
from mgslam.eval.trajectory import Trajectory, write_tum
from mgslam.frontend.flow import make_flow
from mgslam.frontend.sampler import make_sampler
from mgslam.frontend.tracker import Tracker


@dataclass
class RunResult:
    """What a run produced."""

    out_dir: Path
    trajectory: Trajectory
    keyframes: Trajectory
    summary: dict[str, Any]


def select_frames(frames: Iterable[Frame], stride: int, max_frames: int) -> Iterator[Frame]:
    """Every ``stride``-th frame, at most ``max_frames`` of them (0: all)."""
    count = 0
    for position, frame in enumerate(frames):
        if position % max(stride, 1):
            continue
        if max_frames and count >= max_frames:
            return
        count += 1
        yield frame


def peak_memory_mb() -> float:
    """Peak resident memory of this process in MiB."""
    usage = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    return usage / 1024.0 if sys.platform != "darwin" else usage / 2**20


def run_slam(
    reader: SequenceReader,
    config: Config,
    out_dir: Path,
    progress: bool = True,
) -> RunResult:
    """Track ``reader``'s frames with the configured backend and write the run folder."""
    out_dir.mkdir(parents=True, exist_ok=True)
    data, front, back = config["data"], config["frontend"], config["backend"]
    backend = make_backend(back["kind"], back)
    tracker = Tracker(
        front,
        reader.intrinsics,
        backend,
        make_flow(config["flow"]),
        make_sampler(front["sampler"], front["border"], config["run"]["seed"]),
        huber=back["huber"],
        depth_prior_rel=back["depth_prior_sigma"],
        pose_prior_sigma=back["pose_prior_sigma"],
        scale_prior_sigma=back["scale_prior_sigma"],
    )
    total = len(reader)
    expected = len(range(0, total, max(data["stride"], 1)))
    if data["max_frames"]:
        expected = min(expected, data["max_frames"])
    frames = select_frames(reader, data["stride"], data["max_frames"])
    started = time.perf_counter()
    read_time = 0.0
    processed = 0
    bar = tqdm(total=expected, unit="frame", desc="tracking", disable=not progress, file=sys.stderr)
    interrupted = False
    try:
        while True:
            t = time.perf_counter()
            frame = next(frames, None)
            read_time += time.perf_counter() - t
            if frame is None:
                break
            tracker.process(frame)
            processed += 1
            bar.update(1)
            if processed % 10 == 0:
                bar.set_postfix(
                    kf=len(tracker.keyframes),
                    fps=f"{processed / (time.perf_counter() - started):.1f}",
                )
    except KeyboardInterrupt:
        interrupted = True
    finally:
        bar.close()
    if tracker.initialized:
        tracker.finish()
    elapsed = time.perf_counter() - started
    if processed == 0:
        raise MgslamError("empty sequence: no frames to track", reader.root)
    empty = Trajectory(np.zeros(0), np.zeros((0, 4, 4)))
    if tracker.initialized:
        trajectory, keyframes = tracker.trajectory(), tracker.keyframe_trajectory()
    else:
        trajectory = keyframes = empty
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
        "interrupted": interrupted,
        "variables": backend.num_variables(),
        "factors": backend.num_factors(),
        "edges": int(sum(len(e.patches) for e in tracker.graph.edges.values())),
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
    gt = reader.ground_truth()
    if gt is not None and len(trajectory) >= 3:
        summary["ate"] = _evaluate(gt, trajectory, out_dir)
    write_json(out_dir / "summary.json", summary)
    if interrupted:
        raise KeyboardInterrupt
    return RunResult(out_dir, trajectory, keyframes, summary)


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
