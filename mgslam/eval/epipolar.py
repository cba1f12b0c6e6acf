"""Epipolar error of point matches under known camera poses (no depth needed).

A match ``(x1, x2)`` between two views of a static scene lies on the epipolar line that the
views' relative pose gives, whatever the point's depth. The Sampson distance measures, to first
order, how far (in pixels, both points together) a match lies from that constraint: with the
ground-truth poses it is the part of a measured flow's error that no depth explains.
"""

from __future__ import annotations

import numpy as np

from mgslam.geometry import relative_motion


def essential_matrices(
    host_poses: np.ndarray, target_poses: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Essential matrices ``[t]x R`` (n, 3, 3) with ``b_target^T E b_host = 0`` for bearings of
    camera-to-world poses (n, 4, 4), and the translations ``t`` (n, 3) from host to target."""
    r, t = relative_motion(  # host camera -> target camera
        np.asarray(host_poses, dtype=np.float64).reshape(-1, 4, 4),
        np.asarray(target_poses, dtype=np.float64).reshape(-1, 4, 4),
    )
    cross = np.zeros((len(t), 3, 3))
    cross[:, 0, 1], cross[:, 0, 2], cross[:, 1, 2] = -t[:, 2], t[:, 1], -t[:, 0]
    cross[:, 1, 0], cross[:, 2, 0], cross[:, 2, 1] = t[:, 2], -t[:, 1], t[:, 0]
    return cross @ r, t


def fundamental_matrices(
    k: np.ndarray, host_poses: np.ndarray, target_poses: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Fundamental matrices (n, 3, 3) with ``x_target^T F x_host = 0`` for camera-to-world poses
    (n, 4, 4) of one pinhole camera ``k`` (3, 3), and the baselines (n,) between the views."""
    e, t = essential_matrices(host_poses, target_poses)
    k_inv = np.linalg.inv(k)
    return k_inv.T @ e @ k_inv, np.linalg.norm(t, axis=1)


def sampson_distances(
    k: np.ndarray,
    host_poses: np.ndarray,
    target_poses: np.ndarray,
    host_pixels: np.ndarray,
    target_pixels: np.ndarray,
) -> np.ndarray:
    """Sampson distance (px) of each match ``host_pixels[i] -> target_pixels[i]`` (n, 2) under
    the relative pose of ``host_poses[i]`` and ``target_poses[i]`` (n, 4, 4, camera-to-world);
    NaN where the two views share their centre (no epipolar geometry)."""
    f, baseline = fundamental_matrices(k, host_poses, target_poses)
    x1 = np.c_[np.asarray(host_pixels, float).reshape(-1, 2), np.ones(len(f))]
    x2 = np.c_[np.asarray(target_pixels, float).reshape(-1, 2), np.ones(len(f))]
    line2 = np.einsum("nij,nj->ni", f, x1)  # epipolar line of x1 in the target
    line1 = np.einsum("nji,nj->ni", f, x2)  # of x2 in the host
    algebraic = np.einsum("ni,ni->n", x2, line2)
    norm = np.sqrt(line2[:, 0] ** 2 + line2[:, 1] ** 2 + line1[:, 0] ** 2 + line1[:, 1] ** 2)
    scale = max(1.0, float(np.abs(np.asarray(host_poses)[:, :3, 3]).max(initial=0.0)))
    shared = (baseline <= 1e-12 * scale) | (norm == 0)
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(shared, np.nan, np.abs(algebraic) / np.where(shared, 1.0, norm))
