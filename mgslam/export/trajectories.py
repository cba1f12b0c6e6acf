"""``mgslam export kitti|euroc|tum``: a run's trajectory in another file format."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from mgslam.atomic import atomic_open
from mgslam.errors import MgslamError
from mgslam.inspect.graph import GraphSnapshot
from mgslam.trajectory import Trajectory, read_tum, write_euroc_csv, write_kitti, write_tum

FORMATS = ("kitti", "euroc", "tum")
TRAJECTORY_NAME = "trajectory.tum"


def run_trajectory(run: Path, keyframes: bool = False) -> Trajectory:
    """Every tracked frame's pose (the run's ``trajectory.tum``), or the snapshot's keyframes."""
    run = Path(run)
    if keyframes:
        snap = GraphSnapshot.load(run)
        return Trajectory(snap.timestamps, snap.poses)
    if not run.is_dir():
        raise MgslamError("no such run folder", run)
    return read_tum(run / TRAJECTORY_NAME)


def write_trajectory(
    trajectory: Trajectory, fmt: str, out: Path, times: Path | None = None
) -> None:
    """Write ``trajectory`` as ``fmt``; KITTI's timestamps go to ``times`` when given."""
    if len(trajectory) == 0:
        raise MgslamError("the trajectory is empty (tracking never initialized?)", out)
    if not np.isfinite(trajectory.poses).all():
        raise MgslamError("the trajectory holds non-finite poses", out)
    if fmt == "kitti":
        write_kitti(out, trajectory)
        if times is not None:
            with atomic_open(times) as handle:
                handle.writelines(f"{t:.6f}\n" for t in trajectory.timestamps)
    elif fmt == "euroc":
        write_euroc_csv(out, trajectory)
    elif fmt == "tum":
        write_tum(out, trajectory)
    else:
        raise MgslamError(f"unknown trajectory format {fmt!r} (known: {', '.join(FORMATS)})")
