"""Plot of a ground-truth and an aligned estimated trajectory: top view and axes over time."""

from __future__ import annotations

from pathlib import Path

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

from mgslam.atomic import atomic_open
from mgslam.errors import MgslamError
from mgslam.trajectory import Trajectory

AXIS_NAMES = ("x", "y", "z")


def top_view_axes(positions: np.ndarray) -> tuple[int, int]:
    """The two axes (in index order) along which ``positions`` (N, 3) spread the most."""
    spread = np.ptp(np.asarray(positions, dtype=np.float64).reshape(-1, 3), axis=0)
    first, second = sorted(int(i) for i in np.argsort(-spread, kind="stable")[:2])
    return first, second


def plot_trajectories(
    gt: Trajectory, est_aligned: Trajectory, out_png: str | Path, title: str
) -> None:
    """Write a PNG: the top view (the two axes of widest ground-truth spread) of both
    trajectories, and x, y, z over time. Written atomically; MgslamError if it cannot be."""
    if len(gt) == 0 or len(est_aligned) == 0:
        raise MgslamError("nothing to plot: a trajectory is empty", out_png)
    gt_xyz, est_xyz = gt.positions, est_aligned.positions
    a, b = top_view_axes(gt_xyz)
    start = float(min(gt.timestamps[0], est_aligned.timestamps[0]))

    fig = Figure(figsize=(12.0, 6.0), dpi=100, layout="constrained")
    FigureCanvasAgg(fig)
    grid = fig.add_gridspec(3, 2, width_ratios=(1.2, 1.0))
    top = fig.add_subplot(grid[:, 0])
    top.plot(gt_xyz[:, a], gt_xyz[:, b], color="0.6", lw=2.2, label="ground truth")
    top.plot(est_xyz[:, a], est_xyz[:, b], color="tab:blue", lw=1.0, label="estimate (aligned)")
    top.plot(gt_xyz[0, a], gt_xyz[0, b], "o", color="0.2", ms=5, label="start")
    top.set_xlabel(f"{AXIS_NAMES[a]} [m]")
    top.set_ylabel(f"{AXIS_NAMES[b]} [m]")
    top.set_aspect("equal", adjustable="datalim")
    top.grid(True, lw=0.3)
    top.legend(loc="best", fontsize=8)
    top.set_title("top view")
    for axis in range(3):
        ax = fig.add_subplot(grid[axis, 1])
        ax.plot(gt.timestamps - start, gt_xyz[:, axis], color="0.6", lw=2.2)
        ax.plot(est_aligned.timestamps - start, est_xyz[:, axis], color="tab:blue", lw=1.0)
        ax.set_ylabel(f"{AXIS_NAMES[axis]} [m]")
        ax.grid(True, lw=0.3)
        if axis == 2:
            ax.set_xlabel("time [s]")
        else:
            ax.tick_params(labelbottom=False)
    fig.suptitle(title, fontsize=10)
    try:
        with atomic_open(out_png, "wb") as handle:
            fig.savefig(handle, format="png")
    except OSError as exc:
        raise MgslamError(f"cannot write plot: {exc.strerror or exc}", out_png) from None
