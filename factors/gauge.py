"""Gauge factors for monocular SLAM: the first pose is fixed by a prior, scale by a distance."""

from __future__ import annotations

from typing import Any

import gtsam
import numpy as np


def make_distance_factor(
    key_a: int, key_b: int, distance: float, sigma: float
) -> gtsam.CustomFactor:
    """Constrain the distance between the camera centres of two Pose3 variables.

    The error is ``|t_b - t_a| - distance``; Jacobians use gtsam's right perturbation, under which
    a translation increment ``v`` moves the centre by ``R v``.
    """
    noise = gtsam.noiseModel.Isotropic.Sigma(1, sigma)

    def error_fn(
        factor: gtsam.CustomFactor, values: gtsam.Values, H: list[Any] | None
    ) -> np.ndarray:
        pose_a = values.atPose3(factor.keys()[0])
        pose_b = values.atPose3(factor.keys()[1])
        delta = pose_b.translation() - pose_a.translation()
        norm = float(np.linalg.norm(delta))
        unit = delta / max(norm, 1e-12)
        if H is not None:
            ja = np.zeros((1, 6))
            jb = np.zeros((1, 6))
            ja[0, 3:] = -unit @ pose_a.rotation().matrix()
            jb[0, 3:] = unit @ pose_b.rotation().matrix()
            H[0] = ja
            H[1] = jb
        return np.array([norm - distance])

    return gtsam.CustomFactor(noise, [key_a, key_b], error_fn)
