"""Which parts of the camera's own motion an estimate recovers: relative translations per axis.

Over ``step`` frames, the translation of each pose pair expressed in the earlier camera's frame
(x right, y down, z forward) is compared, axis by axis, between estimate and ground truth. Its
correlation is free of the estimate's scale and world frame. A tracker that recovers forward
motion but mistakes sideways motion for rotation (the two move distant points alike) shows a
high z and low x, y correlation.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from mgslam.geometry import invert_pose
from mgslam.trajectory import Trajectory


@dataclass(frozen=True)
class AxisAgreement:
    """Per camera axis (x, y, z): correlation of the relative translations, and the ground
    truth's rms relative translation (m)."""

    step: int
    correlation: np.ndarray
    gt_rms: np.ndarray


def camera_frame_steps(trajectory: Trajectory, step: int) -> np.ndarray:
    """(n - step, 3) translations from pose i to pose i + step in camera i's frame."""
    poses = trajectory.poses
    return (invert_pose(poses[:-step]) @ poses[step:])[:, :3, 3]


def translation_agreement(gt: Trajectory, est: Trajectory, step: int = 10) -> AxisAgreement:
    """Agreement of associated trajectories (same length, pose i with pose i) over ``step``."""
    if len(gt) != len(est):
        raise ValueError(f"trajectories differ in length: {len(gt)} and {len(est)}")
    if step < 1:
        raise ValueError(f"step must be at least 1, got {step}")
    if step >= len(gt) - 1:
        raise ValueError(f"step {step} needs more than {step + 1} poses, got {len(gt)}")
    g, e = camera_frame_steps(gt, step), camera_frame_steps(est, step)
    g0, e0 = g - g.mean(axis=0), e - e.mean(axis=0)
    denom = np.sqrt((g0**2).sum(axis=0) * (e0**2).sum(axis=0))
    corr = np.where(denom > 0, (g0 * e0).sum(axis=0) / np.where(denom > 0, denom, 1.0), 0.0)
    return AxisAgreement(step, corr, np.sqrt((g**2).mean(axis=0)))
