"""Local correlation around reprojected patches, and bilinear patch extraction (grid_sample).

Replaces DPVO's ``altcorr`` CUDA kernels: the correlation of a patch feature with a target
feature map at integer offsets from a fractional position, bilinearly interpolated, equals the
dot product with the feature map bilinearly sampled at the offset positions (zero outside).
"""

from __future__ import annotations

import torch
import torch.nn.functional as F


def offsets(radius: int, device: torch.device | None = None) -> torch.Tensor:
    """(2r+1, 2r+1, 2) integer offsets (dx, dy): first index x, second index y (DPVO's order)."""
    r = torch.arange(-radius, radius + 1, dtype=torch.float32, device=device)
    dx, dy = torch.meshgrid(r, r, indexing="ij")
    return torch.stack([dx, dy], dim=-1)


def patch_grid(centres: torch.Tensor, patch_size: int) -> torch.Tensor:
    """(M, 2, P, P) pixel positions of square patches around ``centres`` (M, 2), rows = y."""
    r = torch.arange(patch_size, dtype=centres.dtype, device=centres.device) - patch_size // 2
    gy, gx = torch.meshgrid(r, r, indexing="ij")
    grid = torch.stack([gx, gy], dim=0)  # (2, P, P)
    return centres[:, :, None, None] + grid[None]


def sample(fmap: torch.Tensor, points: torch.Tensor) -> torch.Tensor:
    """Bilinear samples of ``fmap`` (C, H, W) at pixel ``points`` (..., 2) -> (C, ...).

    Pixel centres sit at integer coordinates; samples outside the map read zeros.
    """
    c, h, w = fmap.shape
    shape = points.shape[:-1]
    flat = points.reshape(1, 1, -1, 2)
    scale = torch.tensor(
        [2.0 / max(w - 1, 1), 2.0 / max(h - 1, 1)], dtype=points.dtype, device=points.device
    )
    grid = flat * scale - 1.0
    out = F.grid_sample(
        fmap[None], grid.to(fmap.dtype), mode="bilinear", padding_mode="zeros", align_corners=True
    )
    return out.reshape(c, *shape)


def extract_patches(fmap: torch.Tensor, centres: torch.Tensor, patch_size: int) -> torch.Tensor:
    """(M, C, P, P) features of ``fmap`` (C, H, W) on patches around ``centres`` (M, 2)."""
    grid = patch_grid(centres, patch_size).permute(0, 2, 3, 1)  # (M, P, P, 2)
    return sample(fmap, grid).permute(1, 0, 2, 3)


def correlate(
    patches: torch.Tensor,
    fmaps: torch.Tensor,
    frames: torch.Tensor,
    coords: torch.Tensor,
    radius: int,
) -> torch.Tensor:
    """Correlation volume of each edge: (E, 2r+1 (dx), 2r+1 (dy), P, P).

    ``patches`` (E, C, P, P) patch features; ``fmaps`` (F, C, H, W) target feature maps;
    ``frames`` (E,) index into ``fmaps``; ``coords`` (E, 2, P, P) positions of the patch pixels
    in the target map (the map's own pixel units). As in DPVO's kernel: dot products on the
    (2r+2)^2 integer pixels around each position (zero outside the map), then bilinear weights.
    """
    e, c, p, _ = patches.shape
    d = 2 * radius + 1
    if e == 0:
        return patches.new_zeros((e, d, d, p, p))
    _, _, h, w = fmaps.shape
    x, y = coords[:, 0], coords[:, 1]  # (E, P, P)
    x0, y0 = torch.floor(x), torch.floor(y)
    fx, fy = (x - x0)[..., None, None], (y - y0)[..., None, None]
    o = torch.arange(-radius, radius + 2, device=coords.device)
    xs = x0.long()[..., None] + o  # (E, P, P, D)
    ys = y0.long()[..., None] + o
    inside = ((ys >= 0) & (ys < h))[..., :, None] & ((xs >= 0) & (xs < w))[..., None, :]
    pix = ys.clamp(0, h - 1)[..., :, None] * w + xs.clamp(0, w - 1)[..., None, :]  # E,P,P,D,D
    flat = fmaps.permute(0, 2, 3, 1).reshape(-1, c)  # a view for channels_last maps
    rows = (frames[:, None, None, None, None] * (h * w) + pix).reshape(-1)
    vecs = torch.index_select(flat, 0, rows).reshape(e * p * p, -1, c)  # (E*P*P, D*D, C)
    feat = patches.permute(0, 2, 3, 1).reshape(e * p * p, c, 1)
    full = torch.bmm(vecs, feat).reshape(e, p, p, d + 1, d + 1) * inside
    out = (
        (1 - fy) * (1 - fx) * full[..., :d, :d]
        + (1 - fy) * fx * full[..., :d, 1:]
        + fy * (1 - fx) * full[..., 1:, :d]
        + fy * fx * full[..., 1:, 1:]
    )  # (E, P, P, dy, dx)
    return out.permute(0, 4, 3, 1, 2)
