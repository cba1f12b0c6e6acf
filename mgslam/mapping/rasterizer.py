"""Differentiable 3D Gaussian rasterizer in pure torch, with C++ (CPU) and gsplat (CUDA) paths.

A small functional API in the manner of gsplat:

- ``project_gaussians``: EWA projection of 3D Gaussians into a pinhole camera (as 3DGS: the
  Jacobian of the perspective map at the mean, a 0.3 px low-pass added to the 2D covariance).
- ``rasterize``: tile-based, depth-sorted front-to-back alpha compositing of projected Gaussians
  (alpha = min(0.99, o exp(-power)), contributions below 1/255 skipped, as 3DGS).
- ``render``: both, returning ``(rgb, depth, alpha)``.

Conventions: quaternions are (w, x, y, z) like 3DGS, gsplat and the PLY layout; ``viewmat`` is
the world-to-camera 4x4 (the inverse of the project's camera-to-world poses); scales and
opacities are activated values (metres, [0, 1]); pixel (row v, column u) sits at coordinate
(u, v), matching ``Intrinsics``.

The torch compositor is a custom autograd function. Gaussians are binned into 4x4-pixel tiles
(by the axis-aligned extent of their alpha >= 1/255 footprint), sorted by depth within each
tile; tiles with similar counts are evaluated together as padded (tiles, pixels, K) blocks, where
a Gaussian's power over a tile's pixels is one matrix product (it is a quadratic in the pixel
coordinates) and colours are composited with a batched matrix product. Transmittance is a
cumulative sum of log(1 - alpha) along K. The backward pass uses 3DGS's suffix sums (again
cumulative sums) and the transposed matrix products; forward blocks are kept for it up to a
memory bound and recomputed beyond. No per-Gaussian Python loops. ``native.py``'s C++ compositor
computes the same sums a tile at a time, its pixels vectorized (several times faster; tested
against this one).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, NamedTuple

import torch
from torch import Tensor

from mgslam.mapping.native import compositor, tile_lists

ALPHA_MIN = 1.0 / 255.0
ALPHA_MAX = 0.99
TILE_SIZE = 4
CHUNK_PIXELS = 1 << 21  # (intersection, pixel) evaluations per chunk
MIN_FILL = 0.8  # share of a chunk's largest tile count its tiles hold (0.5: 28 % slots padded)


class RenderOutput(NamedTuple):
    rgb: Tensor  # (H, W, 3)
    depth: Tensor  # (H, W) expected depth of the visible Gaussians, 0 where alpha is ~0
    alpha: Tensor  # (H, W) accumulated opacity


@dataclass
class Projected:
    """Gaussians in the image: everything ``rasterize`` needs besides colours and opacities."""

    means2d: Tensor  # (N, 2) pixel coordinates
    conics: Tensor  # (N, 3) inverse 2D covariance (a, b, c): power = a dx^2/2 + b dx dy + c dy^2/2
    cov2d: Tensor  # (N, 3) 2D covariance (xx, xy, yy)
    depths: Tensor  # (N,) camera z
    visible: Tensor  # (N,) bool: in front of the near plane


def quat_to_rotmat(quats: Tensor) -> Tensor:
    """Rotation matrices (N, 3, 3) of (w, x, y, z) quaternions (normalized here)."""
    q = quats / quats.norm(dim=-1, keepdim=True).clamp_min(1e-12)
    w, x, y, z = q.unbind(-1)
    return torch.stack(
        [
            1 - 2 * (y * y + z * z),
            2 * (x * y - w * z),
            2 * (x * z + w * y),
            2 * (x * y + w * z),
            1 - 2 * (x * x + z * z),
            2 * (y * z - w * x),
            2 * (x * z - w * y),
            2 * (y * z + w * x),
            1 - 2 * (x * x + y * y),
        ],
        dim=-1,
    ).reshape(*q.shape[:-1], 3, 3)


def project_gaussians(
    means: Tensor,
    quats: Tensor,
    scales: Tensor,
    viewmat: Tensor,
    K: Tensor,  # noqa: N803 - the conventional name
    width: int,
    height: int,
    near: float = 0.01,
    blur: float = 0.3,
) -> Projected:
    """EWA projection of N Gaussians (means (N,3), quats (N,4) wxyz, scales (N,3))."""
    rot = viewmat[:3, :3]
    cam = means @ rot.T + viewmat[:3, 3]
    z = cam[:, 2]
    visible = z > near
    zs = torch.where(visible, z, torch.ones_like(z))
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    # 3DGS clamps the Jacobian's point to 1.3x the field of view
    limx = 1.3 * 0.5 * width / fx
    limy = 1.3 * 0.5 * height / fy
    tx = (cam[:, 0] / zs).clamp(-limx, limx) * zs
    ty = (cam[:, 1] / zs).clamp(-limy, limy) * zs
    zero = torch.zeros_like(zs)
    jac = torch.stack(
        [fx / zs, zero, -fx * tx / zs**2, zero, fy / zs, -fy * ty / zs**2], dim=-1
    ).reshape(-1, 2, 3)
    m = quat_to_rotmat(quats) * scales[:, None, :]  # R S
    t = jac @ rot @ m  # (N, 2, 3): cov2d = t t^T
    xx = (t[:, 0] * t[:, 0]).sum(-1) + blur
    xy = (t[:, 0] * t[:, 1]).sum(-1)
    yy = (t[:, 1] * t[:, 1]).sum(-1) + blur
    det = (xx * yy - xy * xy).clamp_min(1e-12)
    conics = torch.stack([yy / det, -xy / det, xx / det], dim=-1)
    means2d = torch.stack([fx * cam[:, 0] / zs + cx, fy * cam[:, 1] / zs + cy], dim=-1)
    return Projected(means2d, conics, torch.stack([xx, xy, yy], -1), z, visible)


# ------------------------------------------------------------------------------ tile binning


@dataclass
class _Bins:
    """(tile, Gaussian) intersections sorted by tile then depth, and the chunks that cover them.

    A chunk is a set of tiles with similar intersection counts; it is evaluated as a padded
    (tiles, pixels, K) block with K its largest count.
    """

    gauss: Tensor  # (P,) Gaussian index per intersection
    start: Tensor  # (tiles,) first intersection of each tile
    count: Tensor  # (tiles,) intersections of each tile
    chunks: list[Tensor]  # tile ids of each chunk, largest count first
    tiles_x: int
    tiles_y: int
    tile_size: int


def _bin(
    proj: Projected,
    opacities: Tensor,
    width: int,
    height: int,
    tile_size: int,
    chunk_pixels: int,
    native: bool = True,
) -> _Bins:
    """Assign Gaussians to the tiles their alpha >= 1/255 footprint can touch."""
    ts = tile_size
    tiles_x, tiles_y = math.ceil(width / ts), math.ceil(height / ts)
    n_tiles = tiles_x * tiles_y
    with torch.no_grad():
        o = opacities.detach()
        # alpha >= 1/255 needs power <= log(255 o): the ellipse's axis-aligned half extents
        pmax = torch.log((o / ALPHA_MIN).clamp_min(1e-12))
        cov = proj.cov2d.detach()
        ex = torch.sqrt((2 * pmax).clamp_min(0) * cov[:, 0])
        ey = torch.sqrt((2 * pmax).clamp_min(0) * cov[:, 2])
        mx, my = proj.means2d.detach().unbind(-1)
        keep = proj.visible & (pmax > 0) & torch.isfinite(mx) & torch.isfinite(my)
        keep &= (mx + ex >= 0) & (mx - ex <= width - 1) & (my + ey >= 0) & (my - ey <= height - 1)
        # integer pixel coordinates inside the extents, then their tiles
        x0 = torch.ceil(mx - ex).clamp(0, width - 1)
        x1 = torch.floor(mx + ex).clamp(0, width - 1)
        y0 = torch.ceil(my - ey).clamp(0, height - 1)
        y1 = torch.floor(my + ey).clamp(0, height - 1)
        keep &= (x1 >= x0) & (y1 >= y0)
        x0, x1 = torch.div(x0, ts, rounding_mode="floor"), torch.div(x1, ts, rounding_mode="floor")
        y0, y1 = torch.div(y0, ts, rounding_mode="floor"), torch.div(y1, ts, rounding_mode="floor")
        nx = torch.where(keep, x1 - x0 + 1, torch.zeros_like(x0)).long()
        ny = torch.where(keep, y1 - y0 + 1, torch.zeros_like(y0)).long()
        order = torch.argsort(proj.depths.detach(), stable=True)
        lists = tile_lists(order, x0, y0, nx, ny, tiles_x, n_tiles) if native else None
        if lists is None:
            counts_o = (nx * ny)[order]
            gauss = torch.repeat_interleave(order, counts_o)
            first = torch.cumsum(counts_o, 0) - counts_o
            k = torch.arange(len(gauss), device=order.device) - first.repeat_interleave(counts_o)
            nxg = nx[gauss]
            tx = x0[gauss].long() + k % nxg
            ty = y0[gauss].long() + torch.div(k, nxg, rounding_mode="floor")
            tile, perm = torch.sort(ty * tiles_x + tx, stable=True)  # stable: depth order kept
            gauss = gauss[perm]
            count = torch.bincount(tile, minlength=n_tiles)
            lists = gauss, torch.cumsum(count, 0) - count, count
        gauss, start, count = lists
    chunks = _chunks(count, max(1, chunk_pixels // (ts * ts)))
    return _Bins(gauss, start, count, chunks, tiles_x, tiles_y, ts)


def _chunks(count: Tensor, budget: int) -> list[Tensor]:
    """Occupied tiles grouped, largest count first, into blocks of ~``budget`` padded slots.

    A block ends when it would exceed the budget or when counts fall below ``MIN_FILL`` of its
    largest, which bounds the padding.
    """
    by_count = torch.argsort(count, descending=True, stable=True)
    counts = count[by_count].tolist()
    out: list[Tensor] = []
    i, n = 0, len(counts)
    while i < n and counts[i] > 0:
        k = counts[i]
        j = i + 1
        limit = max(1, budget // k)
        while j < n and j - i < limit and counts[j] >= MIN_FILL * k and counts[j] > 0:
            j += 1
        out.append(by_count[i:j])
        i = j
    return out


# ------------------------------------------------------------------------------ compositing
#
# Within a tile, with pixel coordinates (x, y) relative to the tile centre and a Gaussian's
# centre (mx, my) in the same frame, power - log(o) is a quadratic in (x, y):
#   q0 x^2 + q1 x y + q2 y^2 + q3 x + q4 y + q5
# so a whole block's powers are one matrix product of the pixels' monomials (S, 6) with the
# intersections' coefficients (T, 6, K), and the backward's sums over pixels are the transpose.

KEEP_SLOTS = 64_000_000  # forward blocks up to this many slots (~0.6 GB) are kept for the backward
_FAR = 1e4  # power of padded slots (alpha exactly 0)


class _Block(NamedTuple):
    """One chunk of tiles, laid out (tiles T, pixels S, intersections K)."""

    tiles: Tensor  # (T,) tile ids
    g: Tensor  # (T, K) Gaussian ids (0 where padded)
    valid: Tensor  # (T, K) bool: a real intersection
    local: Tensor  # (T, K, 2) Gaussian centre relative to the tile centre
    alpha: Tensor  # (T, S, K) after the 1/255 cut and 0.99 clamp; 0 where padded
    live: Tensor  # (T, S, K) bool: alpha depends on o and power (neither cut nor clamped)
    trans: Tensor  # (T, S, K) transmittance before each intersection
    t_final: Tensor  # (T, S) transmittance after the tile's last Gaussian


def _monomials(ts: int, dtype: torch.dtype, device: torch.device | None = None) -> Tensor:
    """(S, 6) monomials x^2, xy, y^2, x, y, 1 of a tile's pixels about its centre."""
    offs = torch.arange(ts * ts, device=device)
    x = (offs % ts).to(dtype) - (ts - 1) / 2
    y = torch.div(offs, ts, rounding_mode="floor").to(dtype) - (ts - 1) / 2
    return torch.stack([x * x, x * y, y * y, x, y, torch.ones_like(x)], dim=1)


def _block(
    bins: _Bins, tiles: Tensor, means2d: Tensor, conics: Tensor, opacities: Tensor
) -> _Block:
    ts = bins.tile_size
    dtype = means2d.dtype
    cnt = bins.count[tiles]
    k = int(cnt[0])
    slots = torch.arange(k, device=cnt.device)
    valid = slots[None, :] < cnt[:, None]
    index = (bins.start[tiles][:, None] + slots[None, :]).clamp_max(max(len(bins.gauss) - 1, 0))
    g = torch.where(valid, bins.gauss[index], torch.zeros_like(index))
    centre = (
        torch.stack(
            [
                (tiles % bins.tiles_x) * ts,
                torch.div(tiles, bins.tiles_x, rounding_mode="floor") * ts,
            ],
            dim=-1,
        ).to(dtype)
        + (ts - 1) / 2
    )
    local = means2d[g] - centre[:, None, :]  # (T, K, 2)
    mx, my = local[..., 0], local[..., 1]
    a, b, c = conics[g].unbind(-1)
    q5 = 0.5 * a * mx * mx + b * mx * my + 0.5 * c * my * my - torch.log(opacities[g])
    coeffs = torch.stack(
        [
            0.5 * a,
            b,
            0.5 * c,
            -(a * mx + b * my),
            -(b * mx + c * my),
            torch.where(valid, q5, torch.full_like(q5, _FAR)),
        ],
        dim=1,
    )  # (T, 6, K)
    mono = _monomials(ts, dtype, coeffs.device)
    raw = torch.exp(-torch.matmul(mono, coeffs))  # (T, S, K): o exp(-power)
    kept = raw >= ALPHA_MIN
    live = kept & (raw < ALPHA_MAX)
    alpha = torch.where(kept, raw.clamp_max(ALPHA_MAX), torch.zeros_like(raw))
    log1m = torch.log1p(-alpha)
    incl = torch.cumsum(log1m, dim=2)
    trans = torch.exp(incl - log1m)
    return _Block(tiles, g, valid, local, alpha, live, trans, torch.exp(incl[:, :, -1]))


def _coeff_grads(
    d_coeffs: Tensor, blk: _Block, conics: Tensor, opacities: Tensor
) -> tuple[Tensor, Tensor, Tensor]:
    """Chain (T, 6, K) coefficient gradients to means2d, conics and opacities, per (T, K)."""
    d0, d1, d2, d3, d4, d5 = d_coeffs.unbind(1)
    mx, my = blk.local[..., 0], blk.local[..., 1]
    a, b, c = conics[blk.g].unbind(-1)
    d_a = 0.5 * d0 - mx * d3 + 0.5 * mx * mx * d5
    d_b = d1 - my * d3 - mx * d4 + mx * my * d5
    d_c = 0.5 * d2 - my * d4 + 0.5 * my * my * d5
    d_mx = -a * d3 - b * d4 + (a * mx + b * my) * d5
    d_my = -b * d3 - c * d4 + (b * mx + c * my) * d5
    d_o = -d5 / opacities[blk.g]
    return torch.stack([d_mx, d_my], -1), torch.stack([d_a, d_b, d_c], -1), d_o


def _to_image(tiles: Tensor, bins: _Bins, width: int, height: int) -> Tensor:
    """(tiles, S, C) tile-major values as an (H, W, C) image."""
    ts = bins.tile_size
    c = tiles.shape[-1]
    img = tiles.reshape(bins.tiles_y, bins.tiles_x, ts, ts, c).permute(0, 2, 1, 3, 4)
    return img.reshape(bins.tiles_y * ts, bins.tiles_x * ts, c)[:height, :width]


def _to_tiles(img: Tensor, bins: _Bins) -> Tensor:
    """(H, W, C) image as (tiles, S, C), zero-padded to whole tiles."""
    ts = bins.tile_size
    h, w, c = img.shape
    full = img.new_zeros(bins.tiles_y * ts, bins.tiles_x * ts, c)
    full[:h, :w] = img
    full = full.reshape(bins.tiles_y, ts, bins.tiles_x, ts, c).permute(0, 2, 1, 3, 4)
    return full.reshape(bins.tiles_y * bins.tiles_x, ts * ts, c)


class _Composite(torch.autograd.Function):
    """Front-to-back compositing of ``features`` (N, C) over the binned Gaussians."""

    @staticmethod
    def forward(  # type: ignore[override]
        ctx: Any,
        means2d: Tensor,
        conics: Tensor,
        opacities: Tensor,
        features: Tensor,
        background: Tensor,
        bins: _Bins,
        width: int,
        height: int,
    ) -> tuple[Tensor, Tensor]:
        n_tiles = bins.tiles_x * bins.tiles_y
        s = bins.tile_size**2
        acc = features.new_zeros(n_tiles, s, features.shape[1])
        t_final = features.new_ones(n_tiles, s)
        keep = sum(len(t) * int(bins.count[t[0]]) for t in bins.chunks) * s <= KEEP_SLOTS
        kept: list[_Block] = []
        for tiles in bins.chunks:
            blk = _block(bins, tiles, means2d, conics, opacities)
            acc[tiles] = torch.bmm(blk.alpha * blk.trans, features[blk.g])
            t_final[tiles] = blk.t_final
            if keep:
                kept.append(blk)
        out = acc + t_final[:, :, None] * background
        ctx.save_for_backward(means2d, conics, opacities, features, background, t_final)
        ctx.bins, ctx.blocks = bins, kept if keep else None
        t_img = _to_image(t_final[:, :, None], bins, width, height)[..., 0]
        return _to_image(out, bins, width, height), t_img

    @staticmethod
    def backward(ctx: Any, grad_out: Tensor, grad_t: Tensor):  # type: ignore[override]
        means2d, conics, opacities, features, background, t_final = ctx.saved_tensors
        bins: _Bins = ctx.bins
        blocks = ctx.blocks
        ctx.blocks = None
        g_img = _to_tiles(grad_out.contiguous(), bins)  # (tiles, S, C)
        g_t = _to_tiles(grad_t.contiguous()[..., None], bins)[..., 0]  # (tiles, S)
        # the background and T_final outputs both enter through the final transmittance
        tail = t_final * ((g_img * background).sum(-1) + g_t)  # (tiles, S)
        d_means = torch.zeros_like(means2d)
        d_conics = torch.zeros_like(conics)
        d_opac = torch.zeros_like(opacities)
        d_feat = torch.zeros_like(features)
        mono_t = _monomials(bins.tile_size, means2d.dtype, means2d.device).T  # (6, S)
        for i, tiles in enumerate(bins.chunks):
            blk = (
                blocks[i] if blocks is not None else _block(bins, tiles, means2d, conics, opacities)
            )
            gpix = g_img[tiles]  # (T, S, C)
            w = blk.alpha * blk.trans
            # padded slots contribute exact zeros (alpha 0), so no masking is needed
            ids = blk.g.reshape(-1)
            c = features.shape[1]
            d_feat.index_add_(0, ids, torch.bmm(w.transpose(1, 2), gpix).reshape(-1, c))
            fg = torch.bmm(gpix, features[blk.g].transpose(1, 2))  # (T, S, K)
            incl = torch.cumsum(w * fg, dim=2)
            suffix = incl[:, :, -1:] - incl + tail[tiles][:, :, None]
            # d power = -alpha d alpha, with d alpha = T f.g - suffix / (1 - alpha)
            d_power = (suffix / (1.0 - blk.alpha) - blk.trans * fg) * blk.alpha
            d_power = torch.where(blk.live, d_power, torch.zeros_like(d_power))
            d_coeffs = torch.matmul(mono_t, d_power)  # (T, 6, K)
            gm, gc, go = _coeff_grads(d_coeffs, blk, conics, opacities)
            d_means.index_add_(0, ids, gm.reshape(-1, 2))
            d_conics.index_add_(0, ids, gc.reshape(-1, 3))
            d_opac.index_add_(0, ids, go.reshape(-1))
        d_bg = (g_img * t_final[:, :, None]).sum((0, 1))
        return d_means, d_conics, d_opac, d_feat, d_bg, None, None, None


def rasterize(
    proj: Projected,
    features: Tensor,
    opacities: Tensor,
    width: int,
    height: int,
    background: Tensor | None = None,
    tile_size: int = TILE_SIZE,
    chunk_pixels: int = CHUNK_PIXELS,
    native: bool = True,
) -> tuple[Tensor, Tensor]:
    """Composite per-Gaussian ``features`` (N, C); returns ``(image (H,W,C), alpha (H,W))``;
    ``native``: the C++ compositor on a CPU where it builds (``native.py``), else torch's."""
    if background is None:
        background = features.new_zeros(features.shape[1])
    bins = _bin(proj, opacities, width, height, tile_size, chunk_pixels, native)
    composite = compositor(features, _Composite) if native else _Composite
    out, t_final = composite.apply(
        proj.means2d, proj.conics, opacities, features, background, bins, width, height
    )
    return out, 1.0 - t_final


# ------------------------------------------------------------------------------ render


def gsplat_available() -> bool:
    """Whether the optional CUDA fast path (gsplat) can be imported."""
    try:
        import gsplat  # noqa: F401
    except Exception:
        return False
    return torch.cuda.is_available()


def render(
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
    tile_size: int = TILE_SIZE,
    backend: str = "auto",
) -> RenderOutput:
    """Render N Gaussians; ``backend`` "auto": gsplat for CUDA tensors where installed, the C++
    compositor on a CPU where it builds; "torch": the pure-torch compositor. ``rgb`` includes the
    background where alpha < 1; ``depth`` is the composited Gaussians' depth (normalized by alpha).
    """
    if background is None:
        background = colours.new_zeros(3)
    use_gsplat = backend == "gsplat" or (backend == "auto" and means.is_cuda and gsplat_available())
    if use_gsplat:
        return _render_gsplat(
            means, quats, scales, opacities, colours, viewmat, K, width, height, background, near
        )
    proj = project_gaussians(means, quats, scales, viewmat, K, width, height, near=near)
    features = torch.cat([colours, proj.depths[:, None]], dim=1)
    bg = torch.cat([background, background.new_zeros(1)])
    native = backend != "torch"
    out, alpha = rasterize(proj, features, opacities, width, height, bg, tile_size, native=native)
    return _finish(out[..., :3], out[..., 3], alpha)


def _finish(rgb: Tensor, depth_sum: Tensor, alpha: Tensor) -> RenderOutput:
    ok = alpha > 1e-4
    depth = torch.where(ok, depth_sum / alpha.clamp_min(1e-4), torch.zeros_like(depth_sum))
    return RenderOutput(rgb, depth, alpha)


def _render_gsplat(
    means: Tensor, quats: Tensor, scales: Tensor, opacities: Tensor, colours: Tensor,
    viewmat: Tensor, K: Tensor, width: int, height: int, background: Tensor, near: float,  # noqa: N803
) -> RenderOutput:  # fmt: skip
    import gsplat

    colors, alphas, _ = gsplat.rasterization(
        means,
        quats,
        scales,
        opacities,
        colours,
        viewmat[None],
        K[None],
        width,
        height,
        near_plane=near,
        render_mode="RGB+ED",
        packed=False,
    )
    alpha = alphas[0, ..., 0]
    rgb = colors[0, ..., :3] + (1.0 - alpha)[..., None] * background
    # "ED" is already normalized by alpha; undo it so _finish treats both paths alike
    return _finish(rgb, colors[0, ..., 3] * alpha, alpha)
