"""Brute-force per-pixel Gaussian renderer: the test oracle of the tiled rasterizer.

Every pixel evaluates every Gaussian (no tiles, no footprint bounds) with plain torch autograd
and the same rules as 3DGS (alpha = min(0.99, o exp(-power)), skipped below 1/255, depth order).
Only for small images and few Gaussians: memory is O(H W N).
"""

from __future__ import annotations

import torch
from torch import Tensor

from mgslam.mapping.rasterizer import ALPHA_MAX, ALPHA_MIN, RenderOutput


def _rotate(q: Tensor, v: Tensor) -> Tensor:
    """Rotate vectors v (N, 3) by unit quaternions q (N, 4) wxyz: v + 2w (u x v) + 2 u x (u x v)."""
    w, u = q[:, :1], q[:, 1:]
    uv = torch.linalg.cross(u, v)
    return v + 2 * w * uv + 2 * torch.linalg.cross(u, uv)


def render_reference(
    means: Tensor,
    quats: Tensor,
    scales: Tensor,
    opacities: Tensor,
    colours: Tensor,
    viewmat: Tensor,
    K: Tensor,  # noqa: N803
    width: int,
    height: int,
    background: Tensor | None = None,
    near: float = 0.01,
    blur: float = 0.3,
) -> RenderOutput:
    """Render like ``rasterizer.render`` but pixel by pixel over all Gaussians."""
    n = means.shape[0]
    if background is None:
        background = colours.new_zeros(3)
    q = quats / quats.norm(dim=1, keepdim=True)
    eye = torch.eye(3, dtype=means.dtype).expand(n, 3, 3)
    # columns of R: the rotated basis vectors
    rot = torch.stack([_rotate(q, eye[:, :, i]) for i in range(3)], dim=2)
    cov3 = rot @ torch.diag_embed(scales**2) @ rot.transpose(1, 2)
    w_rot, w_t = viewmat[:3, :3], viewmat[:3, 3]
    p = (w_rot @ means.T).T + w_t
    z = p[:, 2]
    front = z > near
    zs = torch.where(front, z, torch.ones_like(z))
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    limx, limy = 1.3 * 0.5 * width / fx, 1.3 * 0.5 * height / fy
    xs = torch.clamp(p[:, 0] / zs, -limx, limx)
    ys = torch.clamp(p[:, 1] / zs, -limy, limy)
    jac = torch.zeros(n, 2, 3, dtype=means.dtype)
    jac[:, 0, 0] = fx / zs
    jac[:, 0, 2] = -fx * xs / zs
    jac[:, 1, 1] = fy / zs
    jac[:, 1, 2] = -fy * ys / zs
    cov_cam = w_rot @ cov3 @ w_rot.T
    cov2 = jac @ cov_cam @ jac.transpose(1, 2) + blur * torch.eye(2, dtype=means.dtype)
    inv = torch.linalg.inv(cov2)  # (N, 2, 2)
    centre = torch.stack([fx * p[:, 0] / zs + cx, fy * p[:, 1] / zs + cy], dim=1)
    vv, uu = torch.meshgrid(
        torch.arange(height, dtype=means.dtype),
        torch.arange(width, dtype=means.dtype),
        indexing="ij",
    )
    pix = torch.stack([uu.reshape(-1), vv.reshape(-1)], dim=1)  # (HW, 2)
    d = pix[:, None, :] - centre[None, :, :]  # (HW, N, 2)
    power = 0.5 * torch.einsum("pni,nij,pnj->pn", d, inv, d)
    raw = opacities[None, :] * torch.exp(-power)
    keep = (raw >= ALPHA_MIN) & front[None, :]
    alpha = torch.where(keep, torch.clamp(raw, max=ALPHA_MAX), torch.zeros_like(raw))
    order = torch.argsort(z.detach(), stable=True)
    alpha = alpha[:, order]
    trans = torch.cumprod(
        torch.cat([torch.ones_like(alpha[:, :1]), 1.0 - alpha[:, :-1]], dim=1), dim=1
    )
    weight = alpha * trans  # (HW, N)
    t_final = trans[:, -1] * (1.0 - alpha[:, -1])
    rgb = weight @ colours[order] + t_final[:, None] * background
    depth_sum = weight @ z[order]
    acc = 1.0 - t_final
    ok = acc > 1e-4
    depth = torch.where(ok, depth_sum / acc.clamp_min(1e-4), torch.zeros_like(depth_sum))
    return RenderOutput(
        rgb.reshape(height, width, 3), depth.reshape(height, width), acc.reshape(height, width)
    )
