"""New Gaussians from a keyframe: its patch centres (the paper's rule) and extra grid seeds.

Patch Gaussians: the centre (x, y) with inverse depth d^-1 back-projects to
mu = R [(x - cx) / (d^-1 fx), (y - cy) / (d^-1 fy), 1 / d^-1] + t; scales (z/fx, z/fy,
2z/(fx+fy)) with z the depth make the Gaussian one pixel wide in its keyframe; colour of the
centre pixel. Grid seeds (an addition: 96 patches per keyframe leave most pixels empty) sit on
a regular pixel grid where the map renders badly, at a depth interpolated (in inverse depth,
piecewise linearly; nearest across depth discontinuities and outside the samples' hull) from the
tracked patches visible there.
"""

from __future__ import annotations

import cv2
import numpy as np
import torch
from scipy.interpolate import NearestNDInterpolator
from scipy.spatial import Delaunay

from mgslam.camera import Intrinsics


def _colour_at(image: np.ndarray, xy: np.ndarray) -> np.ndarray:
    ij = np.round(xy).astype(int)
    ij[:, 0] = np.clip(ij[:, 0], 0, image.shape[1] - 1)
    ij[:, 1] = np.clip(ij[:, 1], 0, image.shape[0] - 1)
    return image[ij[:, 1], ij[:, 0]].astype(np.float32) / 255.0


def back_project(
    xy: np.ndarray, depth: np.ndarray, pose: np.ndarray, intr: Intrinsics
) -> np.ndarray:
    """World points (n, 3) of pixels ``xy`` at z-depths ``depth`` seen from camera-to-world
    ``pose``."""
    cam = np.stack(
        [(xy[:, 0] - intr.cx) / intr.fx * depth, (xy[:, 1] - intr.cy) / intr.fy * depth, depth],
        axis=1,
    )
    return cam @ pose[:3, :3].T + pose[:3, 3]


def window_depth_samples(
    xy: np.ndarray,
    depth: np.ndarray,
    pose: np.ndarray,
    others: list[tuple[np.ndarray, np.ndarray, np.ndarray]],
    intr: Intrinsics,
) -> tuple[np.ndarray, np.ndarray]:
    """Pixels and z-depths of a keyframe's patches (``xy``, ``depth``, camera-to-world ``pose``)
    and of the patches of ``others`` ((xy, depth, pose) of recent keyframes) projected into it."""
    xys, depths = [xy], [depth]
    world_to_cam = np.linalg.inv(pose)
    for oxy, odepth, opose in others:
        world = back_project(oxy, odepth, opose, intr)
        here = world @ world_to_cam[:3, :3].T + world_to_cam[:3, 3]
        z = here[:, 2]
        front = z > 1e-3
        u = intr.fx * here[front, 0] / z[front] + intr.cx
        v = intr.fy * here[front, 1] / z[front] + intr.cy
        inside = (u >= 0) & (u <= intr.width - 1) & (v >= 0) & (v <= intr.height - 1)
        xys.append(np.stack([u[inside], v[inside]], axis=1))
        depths.append(z[front][inside])
    return np.concatenate(xys), np.concatenate(depths)


def pixel_scales(depth: np.ndarray, intr: Intrinsics, pixels: float = 1.0) -> np.ndarray:
    """The paper's scales (z/fx, z/fy, 2z/(fx+fy)), times ``pixels``."""
    return pixels * np.stack(
        [depth / intr.fx, depth / intr.fy, 2 * depth / (intr.fx + intr.fy)], axis=1
    )


def patch_gaussians(
    centres: np.ndarray,
    inv_depths: np.ndarray,
    pose: np.ndarray,
    intr: Intrinsics,
    image: np.ndarray,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """(means, scales, colours) of the Gaussians of a keyframe's patches with positive depth."""
    ok = np.isfinite(inv_depths) & (inv_depths > 1e-6)
    depth = 1.0 / inv_depths[ok]
    xy = centres[ok]
    return (
        torch.as_tensor(back_project(xy, depth, pose, intr), dtype=torch.float32),
        torch.as_tensor(pixel_scales(depth, intr), dtype=torch.float32),
        torch.as_tensor(_colour_at(image, xy)),
    )


def locate(tri: Delaunay, query_xy: np.ndarray) -> np.ndarray:
    """The triangle holding each query (its nearest pixel; -1 outside the hull), by drawing the
    triangles' indices into an image: scipy's ``find_simplex`` falls back to a brute-force search
    for every query outside the hull, seconds per keyframe for a grid over the image."""
    if len(query_xy) == 0:
        return np.zeros(0, dtype=np.int64)
    q = np.rint(query_xy).astype(np.int64)
    lo = q.min(0)
    size = q.max(0) - lo + 1
    ids = np.full((int(size[1]), int(size[0])), -1, dtype=np.int32)
    corners = np.rint(tri.points[tri.simplices] - lo).astype(np.int32)  # (t, 3, 2)
    for i, triangle in enumerate(corners):
        cv2.fillConvexPoly(ids, triangle, int(i))
    return ids[q[:, 1] - lo[1], q[:, 0] - lo[0]].astype(np.int64)


def barycentric(corners: np.ndarray, xy: np.ndarray) -> np.ndarray:
    """(m, 3) barycentric weights of points ``xy`` (m, 2) in triangles ``corners`` (m, 3, 2)
    (scipy's ``Delaunay.transform`` computes them for every triangle, slowly, at first use)."""
    p2 = corners[:, 2]
    a, b = corners[:, 0] - p2, corners[:, 1] - p2
    r = xy - p2
    det = a[:, 0] * b[:, 1] - a[:, 1] * b[:, 0]
    det = np.where(np.abs(det) < 1e-12, 1e-12, det)
    w0 = (r[:, 0] * b[:, 1] - r[:, 1] * b[:, 0]) / det
    w1 = (a[:, 0] * r[:, 1] - a[:, 1] * r[:, 0]) / det
    return np.stack([w0, w1, 1.0 - w0 - w1], axis=1)


def interpolate_depth(
    sample_xy: np.ndarray,
    sample_depth: np.ndarray,
    query_xy: np.ndarray,
    max_ratio: float = 0.0,
) -> np.ndarray:
    """Depth at ``query_xy`` from scattered samples, linear in inverse depth.

    Linear inside a triangle of the samples' Delaunay triangulation whose corners' depths are
    within ``max_ratio`` of each other (any, where ``max_ratio`` <= 0); across a depth
    discontinuity (and outside the hull) the nearest sample's depth, so no seed floats between a
    near object and the wall behind it.
    """
    inv = 1.0 / sample_depth
    if max_ratio <= 0:
        max_ratio = np.inf  # plain linear interpolation
    out = np.full(len(query_xy), np.nan)
    if len(sample_xy) >= 4:
        try:
            tri = Delaunay(sample_xy)
        except Exception:  # degenerate (collinear) samples
            tri = None
        if tri is not None:
            simplex = locate(tri, query_xy)
            inside = simplex >= 0
            corners = tri.simplices[simplex[inside]]  # (m, 3)
            d = inv[corners]
            smooth = d.max(1) <= max_ratio * d.min(1)
            w = barycentric(tri.points[corners], query_xy[inside])
            lin = (w * d).sum(1)
            vals = np.where(smooth, lin, np.nan)
            out[np.nonzero(inside)[0]] = vals
    missing = ~np.isfinite(out)
    if missing.any():
        out[missing] = NearestNDInterpolator(sample_xy, inv)(query_xy[missing])
    return 1.0 / np.maximum(out, 1e-6)


def grid_seeds(
    image: np.ndarray,
    pose: np.ndarray,
    intr: Intrinsics,
    sample_xy: np.ndarray,
    sample_depth: np.ndarray,
    wanted: np.ndarray,
    stride: int,
    max_ratio: float = 0.0,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Gaussians on the ``stride``-pixel grid where ``wanted`` (H, W bool) holds.

    Each is ``0.6 stride`` pixels wide so neighbours overlap; colour is the pixel's.
    """
    h, w = wanted.shape
    ys, xs = np.mgrid[stride // 2 : h : stride, stride // 2 : w : stride]
    sel = wanted[ys, xs]
    xy = np.stack([xs[sel], ys[sel]], axis=1).astype(np.float64)
    empty = (torch.zeros(0, 3),) * 3
    if len(xy) == 0 or len(sample_xy) == 0:
        return empty
    depth = interpolate_depth(sample_xy, sample_depth, xy, max_ratio)
    return (
        torch.as_tensor(back_project(xy, depth, pose, intr), dtype=torch.float32),
        torch.as_tensor(pixel_scales(depth, intr, 0.6 * stride), dtype=torch.float32),
        torch.as_tensor(_colour_at(image, xy)),
    )
