"""Umeyama alignment of an estimated trajectory onto the ground truth: Sim(3), SE(3) or none."""

from __future__ import annotations

import numpy as np

from mgslam.errors import MgslamError
from mgslam.geometry import make_pose
from mgslam.trajectory import Trajectory

ALIGN_MODES = ("sim3", "se3", "none")


def umeyama(
    src: np.ndarray, dst: np.ndarray, with_scale: bool
) -> tuple[np.ndarray, np.ndarray, float]:
    """Least-squares ``(R, t, s)`` with ``dst ~ s R src + t`` (Umeyama 1991); ``s = 1`` unless
    ``with_scale``.

    ``src`` and ``dst`` are (N, 3) corresponding points. Raises MgslamError for fewer than 3
    points, identical points, or points on one line (the rotation about it is undetermined).
    """
    src = np.asarray(src, dtype=np.float64)
    dst = np.asarray(dst, dtype=np.float64)
    if src.ndim != 2 or src.shape[1] != 3 or src.shape != dst.shape:
        raise MgslamError(f"alignment needs two (N, 3) point sets, got {src.shape} and {dst.shape}")
    n = len(src)
    if n < 3:
        raise MgslamError(f"alignment needs at least 3 matched positions, got {n}")
    if not (np.all(np.isfinite(src)) and np.all(np.isfinite(dst))):
        raise MgslamError("alignment input holds non-finite positions")
    mean_src = src.mean(axis=0)
    mean_dst = dst.mean(axis=0)
    src_c = src - mean_src
    dst_c = dst - mean_dst
    var_src = float(np.sum(src_c**2)) / n
    var_dst = float(np.sum(dst_c**2)) / n
    # Spread below this (relative to the coordinates' size) is rounding noise: all identical.
    tiny = (1e-12 * max(1.0, float(np.abs(src).max()), float(np.abs(dst).max()))) ** 2
    if var_src <= tiny or var_dst <= tiny:
        which = "estimated" if var_src <= tiny else "ground-truth"
        raise MgslamError(f"cannot align: all {n} {which} positions are identical")
    cov = dst_c.T @ src_c / n
    u, d, vt = np.linalg.svd(cov)
    if d[1] <= 1e-12 * d[0]:
        raise MgslamError(
            f"cannot align: the {n} matched positions lie on a line, the rotation is undetermined"
        )
    sign = np.ones(3)
    if np.linalg.det(u) * np.linalg.det(vt) < 0.0:
        sign[2] = -1.0
    rotation = (u * sign) @ vt
    scale = float(np.dot(d, sign) / var_src) if with_scale else 1.0
    translation = mean_dst - scale * rotation @ mean_src
    return rotation, translation, scale


def align(est: Trajectory, gt: Trajectory, mode: str) -> tuple[Trajectory, np.ndarray, float]:
    """Align the camera positions of ``est`` onto those of ``gt`` (same length, associated).

    ``mode``: "sim3" (rotation, translation and scale), "se3" (rotation and translation) or
    "none". Returns the aligned trajectory, the rigid 4x4 transform ``T = [R | t]`` and the
    scale ``s``: every pose ``P`` of ``est`` becomes ``T @ P`` after its position is scaled by
    ``s`` (positions ``x -> s R x + t``), as evo's ``align``.
    """
    if mode not in ALIGN_MODES:
        raise MgslamError(f"unknown alignment {mode!r}: use one of {', '.join(ALIGN_MODES)}")
    if len(est) != len(gt):
        raise MgslamError(
            f"alignment needs associated trajectories, got {len(est)} and {len(gt)} poses"
        )
    if mode == "none":
        return Trajectory(est.timestamps.copy(), est.poses.copy()), np.eye(4), 1.0
    rotation, translation, scale = umeyama(est.positions, gt.positions, mode == "sim3")
    transform = make_pose(rotation, translation)
    return est.transformed(transform, scale), transform, scale
