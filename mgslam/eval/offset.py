"""The ground truth's reference point as a fixed offset from the camera centre (a lever arm).

Motion capture tracks markers; the ground truth is their pose moved to the camera by a calibrated
offset. Where that offset is off, or an estimate is biased like one, a rotation about the camera
moves the two trajectories' positions apart by (R - I) l. ``fit_reference_offset`` finds the
offset ``l`` (in the camera frame) that best explains an estimate: the ATE after it tells a
reference-point offset (a large drop with one consistent ``l``) from drift (little drop).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.optimize import least_squares

from mgslam.eval.align import umeyama
from mgslam.trajectory import Trajectory


@dataclass(frozen=True)
class OffsetFit:
    """The fitted offset (3,) in metres, camera frame, and the ATE RMSE (m) before and after."""

    offset: np.ndarray
    ate_before: float
    ate_after: float


def fit_reference_offset(gt: Trajectory, est: Trajectory, with_scale: bool = True) -> OffsetFit:
    """Offset ``l`` minimising the aligned error between ``est`` and the ground-truth positions
    moved by ``R_gt l`` (poses associated already, same length); the alignment is Umeyama's
    closed form for each ``l`` (variable projection), ``l`` a least-squares fit over it."""
    p_est, p_gt, rot_gt = est.positions, gt.positions, gt.poses[:, :3, :3]

    def residual(offset: np.ndarray) -> np.ndarray:
        target = p_gt + rot_gt @ offset
        r, t, s = umeyama(p_est, target, with_scale)
        return (s * p_est @ r.T + t - target).ravel()

    def rmse(res: np.ndarray) -> float:
        return float(np.sqrt(3.0 * np.mean(res**2)))

    fit = least_squares(residual, np.zeros(3), x_scale=0.01, xtol=1e-12, ftol=1e-12)
    return OffsetFit(fit.x, rmse(residual(np.zeros(3))), rmse(fit.fun))
