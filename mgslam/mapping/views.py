"""What the mapper trains on: keyframe views, their cameras, and renders of a map snapshot."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from mgslam.camera import Intrinsics
from mgslam.mapping.gaussians import MapSnapshot
from mgslam.mapping.rasterizer import RenderOutput, render
from mgslam.mapping.seeding import back_project


def scaled_intrinsics(intr: Intrinsics, factor: int) -> Intrinsics:
    """Intrinsics of the image downscaled by an integer ``factor`` (1: unchanged)."""
    if factor <= 1:
        return intr
    return intr.resized(intr.width // factor, intr.height // factor)


def view_matrix(pose: np.ndarray, device: torch.device | str = "cpu") -> torch.Tensor:
    """World-to-camera 4x4 of a camera-to-world pose."""
    inv = np.linalg.inv(np.asarray(pose, dtype=np.float64))
    return torch.as_tensor(inv, dtype=torch.float32, device=device)


def render_snapshot(
    snap: MapSnapshot, pose: np.ndarray, intr: Intrinsics, background: torch.Tensor | None = None
) -> RenderOutput:
    """Render a map snapshot at camera-to-world ``pose`` (no gradients), on its device."""
    dev = snap.means.device
    if background is not None:
        background = background.to(dev)
    with torch.no_grad():
        return render(
            snap.means, snap.quats, snap.scales, snap.opacities, snap.colours,
            view_matrix(pose, dev), torch.as_tensor(intr.K, dtype=torch.float32, device=dev),
            intr.width, intr.height, background,
        )  # fmt: skip


@dataclass
class View:
    frame: int
    timestamp: float
    images: dict[int, torch.Tensor]  # downscale factor -> (H, W, 3) uint8
    patch_xy: np.ndarray
    patch_depth: np.ndarray  # z-depth of its patches (camera frame)
    mapping: bool = True  # a mapping keyframe (window training, seeds); else final refinement only

    def image(self, factor: int) -> torch.Tensor:
        """The view at 1/``factor`` resolution as (H, W, 3) float in [0, 1]."""
        return self.images[factor].float() / 255.0


def covisible_share(
    xy: np.ndarray, depth: np.ndarray, pose: np.ndarray, other_pose: np.ndarray, intr: Intrinsics
) -> float:
    """Share of the points at pixels ``xy`` and z-depths ``depth`` of a view at ``pose`` that
    fall inside the image of a view at ``other_pose`` (in front of it)."""
    if len(xy) == 0:
        return 0.0
    world = back_project(xy, depth, pose, intr)
    cam = (world - other_pose[:3, 3]) @ other_pose[:3, :3]
    z = cam[:, 2]
    front = z > 1e-6
    u = cam[front, 0] / z[front] * intr.fx + intr.cx
    v = cam[front, 1] / z[front] * intr.fy + intr.cy
    inside = (u >= 0) & (u < intr.width) & (v >= 0) & (v < intr.height)
    return float(inside.sum()) / len(xy)
