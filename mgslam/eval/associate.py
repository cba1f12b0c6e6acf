"""Timestamp association of a ground-truth and an estimated trajectory, as evo does it."""

from __future__ import annotations

import math

import numpy as np

from mgslam.errors import MgslamError
from mgslam.trajectory import Trajectory


def nearest_stamps(
    stamps: np.ndarray, targets: np.ndarray, max_diff: float
) -> tuple[np.ndarray, np.ndarray]:
    """For each of ``stamps`` the index of the nearest of ``targets`` within ``max_diff``.

    Returns ``(i, j)``: ``stamps[i]`` matched ``targets[j]``; stamps with no target within
    ``max_diff`` are left out. Ties go to the earlier target. ``targets`` that are not sorted
    are searched linearly.
    """
    stamps = np.asarray(stamps, dtype=np.float64)
    targets = np.asarray(targets, dtype=np.float64)
    if len(stamps) == 0 or len(targets) == 0:
        return np.zeros(0, dtype=int), np.zeros(0, dtype=int)
    if np.any(np.diff(targets) < 0):
        best = np.empty(len(stamps), dtype=int)
        gap = np.empty(len(stamps))
        for i, stamp in enumerate(stamps):
            diffs = np.abs(targets - stamp)
            best[i] = int(np.argmin(diffs))
            gap[i] = diffs[best[i]]
        keep = np.nonzero(gap <= max_diff)[0]
        return keep, best[keep]
    # Sorted targets: the nearest one is just after or just before the insertion point.
    upper = np.minimum(np.searchsorted(targets, stamps, side="right"), len(targets) - 1)
    diff_up = targets[upper] - stamps
    lower = upper - 1
    diff_low = np.where(lower >= 0, stamps - targets[np.maximum(lower, 0)], np.inf)
    in_range = (stamps >= targets[0] - max_diff) & (stamps <= targets[-1] + max_diff)
    take_up = in_range & (diff_up <= max_diff) & (diff_up < diff_low)
    take_low = in_range & ~take_up & (diff_low <= max_diff) & (diff_low <= diff_up)
    keep = np.nonzero(take_up | take_low)[0]
    return keep, np.where(take_up, upper, lower)[keep]


def associate(
    gt: Trajectory,
    est: Trajectory,
    max_diff: float = 0.01,
    offset: float = 0.0,
    *,
    gt_name: str | None = None,
    est_name: str | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Indices ``(gt_idx, est_idx)`` of the poses of ``gt`` and ``est`` taken at the same time.

    As evo's ``associate_trajectories``: every pose of the trajectory with fewer poses (``est``
    when both have as many) is paired with the nearest-in-time pose of the other within
    ``max_diff`` seconds; ``offset`` is added to the estimate's timestamps. Pairs come in
    the order of the shorter trajectory. As in evo, two poses of the shorter trajectory can
    share a partner when they lie closer together than the other's spacing.
    Raises MgslamError when nothing matches (naming ``gt_name`` and ``est_name`` if given).
    """
    if not (math.isfinite(max_diff) and max_diff >= 0):
        raise MgslamError(f"max_diff must be a non-negative number of seconds, got {max_diff}")
    if not math.isfinite(offset):
        raise MgslamError(f"time offset must be a finite number of seconds, got {offset}")
    est_longer = len(est) > len(gt)
    if est_longer:
        gt_idx, est_idx = nearest_stamps(gt.timestamps, est.timestamps + offset, max_diff)
    else:
        est_idx, gt_idx = nearest_stamps(est.timestamps, gt.timestamps - offset, max_diff)
    if len(gt_idx) == 0:
        between = ""
        if gt_name is not None or est_name is not None:
            between = f" between {gt_name or 'ground truth'} and {est_name or 'estimate'}"
        shift = f" and time offset {offset:g} s" if offset else ""
        raise MgslamError(
            f"no timestamps matched{between} within max_diff {max_diff:g} s{shift} "
            f"({len(gt)} ground-truth and {len(est)} estimated poses)"
        )
    return gt_idx, est_idx


def interpolated_poses(
    trajectory: Trajectory, stamps: np.ndarray, max_diff: float
) -> tuple[np.ndarray, np.ndarray]:
    """The poses of ``trajectory`` at the times ``stamps``: between the two poses around a stamp
    (rotation along the geodesic, position linearly) where both lie within ``max_diff`` seconds
    of it, else the nearest pose within ``max_diff``. Returns ``(i, poses)``: ``stamps[i]`` got
    ``poses`` (k, 4, 4); stamps with no pose that near are left out.

    Nearest-stamp association is what ATE uses (positions change little in a few ms); relative
    rotations between frames need the interpolation: at 40 degrees/s, the 5 ms to a 100 Hz
    ground truth's nearest pose turn a 525 px camera by 1.8 px.
    """
    stamps = np.asarray(stamps, dtype=np.float64)
    order = np.argsort(trajectory.timestamps, kind="stable")
    times, poses = trajectory.timestamps[order], trajectory.poses[order]
    first = np.concatenate([[True], np.diff(times) > 0])  # a repeated stamp: its first pose
    times, poses = times[first], poses[first]
    kept, nearest = nearest_stamps(stamps, times, max_diff)
    out = poses[nearest].copy()
    at = stamps[kept]
    after = np.minimum(np.searchsorted(times, at, side="right"), len(times) - 1)
    before = np.maximum(after - 1, 0)
    between = (
        (times[before] <= at)
        & (at < times[after])
        & (at - times[before] <= max_diff)
        & (times[after] - at <= max_diff)
    )
    if between.any():
        out[between] = Trajectory(times, poses).interpolated(at[between]).poses
    return kept, out
