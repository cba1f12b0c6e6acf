"""Vectorized reprojection of patches from host frames into target frames (no Jacobians), and of
the patch graph's patches at the backend's estimate."""

from __future__ import annotations

import numpy as np

from mgslam.backend.solvers import GraphBackend
from mgslam.camera import Intrinsics
from mgslam.factors.reprojection import bearings
from mgslam.frontend.patch_graph import PatchGraph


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


class PatchProjector:
    """Patches of the graph reprojected at the backend's current poses and depths."""

    def __init__(self, graph: PatchGraph, backend: GraphBackend, intrinsics: Intrinsics):
        self.graph = graph
        self.backend = backend
        self.calib = intrinsics.vector
        self.size = (intrinsics.width, intrinsics.height)

    def host_poses(self, ids: np.ndarray) -> np.ndarray:
        """Camera-to-world poses (n, 4, 4) of the host frames of patches ``ids``."""
        hosts, index = np.unique(self.graph.host[ids], return_inverse=True)
        if len(hosts) == 0:
            return np.zeros((0, 4, 4))
        return self.backend.poses(hosts)[index.reshape(-1)]

    def reproject(
        self, ids: np.ndarray, depth: np.ndarray, target_pose: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray]:
        """Pixels of patches ``ids`` at inverse depths ``depth`` in a camera at ``target_pose``,
        and the mask of those in front of it."""
        host_poses = self.host_poses(ids)
        targets = np.broadcast_to(target_pose, host_poses.shape)
        return reproject(host_poses, targets, self.graph.centre[ids], depth, self.calib)

    def world_points(self, ids: np.ndarray, depth: np.ndarray) -> np.ndarray:
        """World points (n, 3) of patches ``ids`` at inverse depths ``depth``."""
        cam = bearings(self.calib, self.graph.centre[ids]) / np.maximum(depth, 1e-6)[:, None]
        poses = self.host_poses(ids)
        return np.einsum("nij,nj->ni", poses[:, :3, :3], cam) + poses[:, :3, 3]

    def inside(self, pixels: np.ndarray, margin: float = 4.0) -> np.ndarray:
        """Which ``pixels`` lie at least ``margin`` pixels inside the image."""
        w, h = self.size
        return (
            (pixels[:, 0] >= margin)
            & (pixels[:, 0] <= w - 1 - margin)
            & (pixels[:, 1] >= margin)
            & (pixels[:, 1] <= h - 1 - margin)
        )
