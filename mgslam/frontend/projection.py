"""Vectorized reprojection of patches from host frames into target frames (no Jacobians)."""

from __future__ import annotations

import numpy as np

from mgslam.factors.reprojection import bearings


def reproject(
    host_poses: np.ndarray,
    target_poses: np.ndarray,
    centres: np.ndarray,
    inv_depths: np.ndarray,
    calib: np.ndarray,
) -> tuple[np.ndarray, np.ndarray]:
    """Pixels (E, 2) of patch centres reprojected from their host into their target frame.

    ``host_poses``/``target_poses`` are camera-to-world (E, 4, 4); ``calib`` is (fx, fy, cx, cy).
    Returns the pixels and a mask of edges whose point lies in front of the target camera.
    """
    fx, fy, cx, cy = calib
    rays = bearings(calib, centres)
    # point in target camera, up to the positive factor 1/d: R_tw (R_wh ray + t_wh d - t_wt d)
    r_th = np.einsum("eji,ejk->eik", target_poses[:, :3, :3], host_poses[:, :3, :3])
    t_th = np.einsum(
        "eji,ej->ei", target_poses[:, :3, :3], host_poses[:, :3, 3] - target_poses[:, :3, 3]
    )
    x = np.einsum("eij,ej->ei", r_th, rays) + t_th * inv_depths[:, None]
    z = x[:, 2]
    valid = z > 1e-6 * np.maximum(1.0, np.abs(inv_depths))
    zs = np.where(valid, z, 1.0)
    pixels = np.stack([fx * x[:, 0] / zs + cx, fy * x[:, 1] / zs + cy], axis=1)
    return pixels, valid
