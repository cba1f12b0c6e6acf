"""The synthetic room's CPU ray-cast renderer (open3d RaycastingScene) and its textures.

Every surface carries a procedural texture evaluated at the 3D hit point (in the plane across
the dominant axis of its face normal): a per-material mix of two colours by smooth noise, one
pattern (stripes, tiles, bricks, spots, marble or planks) and five octaves of detail noise,
each octave and pattern faded to its mean where the pixel footprint would alias it. The noise
is a periodic cubic B-spline through a 256 x 256 random lattice, tabulated once per scene and
looked up with cv2.remap. Shading is Lambertian (three directional lights plus ambient, no
shadows), so a surface point has the same colour from every view: the renders are
photometrically consistent with their depth and poses.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass

import cv2
import numpy as np
import open3d as o3d

from mgslam.camera import Intrinsics
from mgslam.data.synthetic_scene import LATTICE, TEXELS, Pattern, SyntheticScene

_NOISE_SIZE = LATTICE * TEXELS
_ROW = 1024  # cv2.remap maps are laid out in rows of this many points
_LIGHTS = np.array([[0.35, 0.25, 0.90], [-0.60, -0.45, 0.35], [0.30, -0.80, -0.30]])
_LIGHTS /= np.linalg.norm(_LIGHTS, axis=1, keepdims=True)
_LIGHT_GAIN = np.array([0.45, 0.30, 0.15], dtype=np.float32)
_AMBIENT = 0.40
_DETAIL_WEIGHTS = (0.45, 0.42, 0.38, 0.34, 0.30)  # finest octave first
_LACUNARITY = 1.93  # not 2, so the octaves' lattice periods do not line up


@functools.lru_cache(maxsize=8)
def camera_rays(intrinsics: Intrinsics) -> np.ndarray:
    """Ray directions (H*W, 3) float32 in the camera frame with z = 1, pixel centres at integers.

    Distorted intrinsics give the rays of the distorted pixels (via cv2.undistortPoints).
    """
    w, h = intrinsics.width, intrinsics.height
    u, v = np.meshgrid(np.arange(w, dtype=np.float64), np.arange(h, dtype=np.float64))
    if intrinsics.is_distorted:
        pts = np.stack([u.ravel(), v.ravel()], axis=1)[:, None, :]
        und = cv2.undistortPoints(pts, intrinsics.K, np.asarray(intrinsics.distortion, float))
        x, y = und[:, 0, 0], und[:, 0, 1]
    else:
        x = (u.ravel() - intrinsics.cx) / intrinsics.fx
        y = (v.ravel() - intrinsics.cy) / intrinsics.fy
    rays = np.stack([x, y, np.ones_like(x)], axis=1).astype(np.float32)
    rays.flags.writeable = False
    return rays


def render_view(
    scene: SyntheticScene,
    pose: np.ndarray,
    intrinsics: Intrinsics,
    supersample: int | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Render the camera-to-world ``pose``: RGB uint8 (H, W, 3) and z-depth float32 metres.

    Colour is rendered at ``supersample`` times the resolution and area-averaged (default: 2
    for images of at most 320x240 pixels, else 1); depth is the z-depth of each pixel centre's
    ray, 0 where a ray hits nothing (never inside the closed room).
    """
    if supersample is None:
        supersample = 2 if intrinsics.width * intrinsics.height <= 320 * 240 else 1
    pose = np.asarray(pose, dtype=np.float64)
    if supersample <= 1:
        return _render(scene, pose, intrinsics, colour=True)
    w, h = intrinsics.width, intrinsics.height
    fine = intrinsics.resized(w * supersample, h * supersample)
    rgb, _ = _render(scene, pose, fine, colour=True)
    _, depth = _render(scene, pose, intrinsics, colour=False)
    return cv2.resize(rgb, (w, h), interpolation=cv2.INTER_AREA), depth


def _render(
    scene: SyntheticScene, pose: np.ndarray, intrinsics: Intrinsics, colour: bool
) -> tuple[np.ndarray, np.ndarray]:
    """Cast one ray per pixel of ``intrinsics``; shade the hits where ``colour``."""
    h, w = intrinsics.height, intrinsics.width
    rot = pose[:3, :3].astype(np.float32)
    origin = pose[:3, 3].astype(np.float32)
    cam = camera_rays(intrinsics)
    # rotate without BLAS: its worker threads spin against open3d's and slow both down
    dirs = cam[:, 0:1] * rot[:, 0] + cam[:, 1:2] * rot[:, 1] + cam[:, 2:3] * rot[:, 2]
    rays = np.empty((len(dirs), 6), dtype=np.float32)
    rays[:, :3] = origin
    rays[:, 3:] = dirs
    ans = scene.raycaster.cast_rays(o3d.core.Tensor.from_numpy(rays))
    t_hit = ans["t_hit"].numpy()
    finite = np.isfinite(t_hit)
    depth = np.where(finite, t_hit, 0.0).astype(np.float32)
    image = np.zeros((h * w, 3), dtype=np.uint8)
    if colour and finite.any():
        tri = ans["primitive_ids"].numpy()
        uv = ans["primitive_uvs"].numpy()
        focal = 0.5 * (intrinsics.fx + intrinsics.fy)
        if finite.all():  # the usual case inside the closed room: no subsetting
            rgb = _shade(scene, origin, dirs, t_hit, tri.astype(np.intp), uv, focal)
            rgb *= 255.0
            rgb += 0.5
            image[:] = rgb
        else:
            hit = np.nonzero(finite)[0]
            t = t_hit[hit]
            rgb = _shade(scene, origin, dirs[hit], t, tri[hit].astype(np.intp), uv[hit], focal)
            image[hit] = rgb * 255.0 + 0.5
    return image.reshape(h, w, 3), depth.reshape(h, w)


def _shade(
    scene: SyntheticScene,
    origin: np.ndarray,
    d: np.ndarray,
    t: np.ndarray,
    tri: np.ndarray,
    uv: np.ndarray,
    focal: float,
) -> np.ndarray:
    """Linear RGB in [0, 1] (M, 3) of the hit points ``origin + t * d``."""
    x = origin[0] + t * d[:, 0]
    y = origin[1] + t * d[:, 1]
    z = origin[2] + t * d[:, 2]
    n = np.take(scene.tri_normals[:, 0], tri, axis=0)  # flat faces: any corner's normal
    smooth = np.nonzero(np.take(scene.tri_smooth, tri))[0]
    if len(smooth):
        corner = np.take(scene.tri_normals, tri[smooth], axis=0)
        u, v = uv[smooth, 0:1], uv[smooth, 1:2]
        ns = (1.0 - u - v) * corner[:, 0] + u * corner[:, 1] + v * corner[:, 2]
        n[smooth] = ns / np.maximum(np.linalg.norm(ns, axis=1, keepdims=True), 1e-9)
    dn = n[:, 0] * d[:, 0] + n[:, 1] * d[:, 1] + n[:, 2] * d[:, 2]
    dlen = np.sqrt(d[:, 0] * d[:, 0] + d[:, 1] * d[:, 1] + d[:, 2] * d[:, 2])
    cos = np.abs(dn) / dlen
    footprint = t / (focal * dlen * np.maximum(cos, 0.25))
    mat = np.take(scene.tri_material, tri)
    axis = np.take(scene.tri_axis, tri)
    colour = _albedo(scene, x, y, z, footprint, mat, axis)
    facing = -np.sign(dn)  # turn the normal towards the camera
    light = np.full(len(t), _AMBIENT, dtype=np.float32)
    for direction, gain in zip(_LIGHTS.astype(np.float32), _LIGHT_GAIN, strict=True):
        lam = n[:, 0] * direction[0] + n[:, 1] * direction[1] + n[:, 2] * direction[2]
        lam *= facing
        np.maximum(lam, 0.0, out=lam)
        lam *= gain
        light += lam
    colour *= light[:, None]
    return np.clip(colour, 0.0, 1.0, out=colour)


def _lookup(noise: np.ndarray, u: np.ndarray, v: np.ndarray) -> np.ndarray:
    """The noise image at (u, v) lattice cells (any reals; wrapped), bilinearly interpolated."""
    n = len(u)
    size = -(-max(n, 1) // _ROW) * _ROW
    maps = []
    for coord in (u, v):
        texel = np.empty(size, dtype=np.float32)
        texel[n:] = 0.0
        np.multiply(coord, TEXELS, out=texel[:n])
        # wrap here: cv2.remap keeps coordinates in 16 bits
        texel -= np.floor(texel * (1.0 / _NOISE_SIZE)) * _NOISE_SIZE
        maps.append(texel.reshape(-1, _ROW))
    out = cv2.remap(noise, maps[0], maps[1], cv2.INTER_LINEAR, borderMode=cv2.BORDER_WRAP)
    return out.reshape(-1)[:n]


def _cell_value(lattice: np.ndarray, i: np.ndarray, j: np.ndarray, k: np.ndarray) -> np.ndarray:
    """A random number in [0, 1) per integer cell (i, j), varied by ``k``."""
    m = LATTICE - 1
    kk = k.astype(np.intp)
    idx = ((i.astype(np.intp) + 17 * kk) & m) * LATTICE
    idx += (j.astype(np.intp) + 31 * kk) & m
    return np.take(lattice, idx)


def _fade(scale: np.ndarray, footprint: np.ndarray, start: float, full: float) -> np.ndarray:
    """0 where a feature of size ``scale`` spans under ``start`` pixels, 1 above ``full``."""
    return np.clip((scale / footprint - start) / (full - start), 0.0, 1.0)


def _smoothstep(a: float, b: float, x: np.ndarray) -> np.ndarray:
    """Hermite step from 0 at ``a`` to 1 at ``b``."""
    t = np.clip((x - a) / (b - a), 0.0, 1.0)
    return t * t * (3.0 - 2.0 * t)


@dataclass
class _Hits:
    """Hit points of one material group and their per-point material parameters.

    ``s``, ``t`` are the planar texture coordinates (metres) across the dominant axis of the
    face normal; ``ou``, ``ov``, ``ow`` the material's noise offsets, varied per axis.
    """

    x: np.ndarray
    y: np.ndarray
    z: np.ndarray
    s: np.ndarray
    t: np.ndarray
    footprint: np.ndarray
    mat: np.ndarray
    axis: np.ndarray
    ou: np.ndarray
    ov: np.ndarray
    ow: np.ndarray
    params: dict[str, np.ndarray]

    def get(self, name: str) -> np.ndarray:
        """Parameter ``name`` of each point's material."""
        return np.take(self.params[name], self.mat)

    def subset(self, sel: np.ndarray) -> _Hits:
        """The points ``sel`` only."""
        fields = (self.x, self.y, self.z, self.s, self.t, self.footprint, self.mat, self.axis)
        offsets = (self.ou, self.ov, self.ow)
        return _Hits(*(f[sel] for f in fields), *(o[sel] for o in offsets), self.params)

    def along(self) -> np.ndarray:
        """Coordinate (metres) along the material's direction vector."""
        return (
            self.x * self.get("direction0")
            + self.y * self.get("direction1")
            + self.z * self.get("direction2")
        )


def _albedo(
    scene: SyntheticScene,
    x: np.ndarray,
    y: np.ndarray,
    z: np.ndarray,
    footprint: np.ndarray,
    mat: np.ndarray,
    axis: np.ndarray,
) -> np.ndarray:
    """Surface colour (M, 3) of material ``mat`` at the points, anti-aliased for ``footprint``."""
    noise = scene.noise
    params = scene.params
    s = np.where(axis == 0, y, x)
    t = np.where(axis == 2, y, z)
    shift = axis.astype(np.float32)
    ou = np.take(params["offset0"], mat) + 91.7 * shift
    ov = np.take(params["offset1"], mat) + 37.3 * shift
    ow = np.take(params["offset2"], mat) + shift
    hits = _Hits(x, y, z, s, t, footprint, mat, axis, ou, ov, ow, params)
    inv = hits.get("base_inv_cell")
    mix = _smoothstep(0.3, 0.7, _lookup(noise, s * inv + ou, t * inv + ov))

    pattern = hits.get("pattern")
    value = np.zeros(len(x), dtype=np.float32)
    bright = np.ones(len(x), dtype=np.float32)
    for kind in np.unique(pattern):
        if kind == Pattern.PLAIN:
            continue
        sel = np.nonzero(pattern == kind)[0]
        value[sel], bright[sel] = _PATTERN_FUNCS[Pattern(kind)](hits.subset(sel), scene)
    value *= hits.get("strength")

    detail = np.zeros(len(x), dtype=np.float32)
    cell = hits.get("detail_cell")
    for k, weight in enumerate(_DETAIL_WEIGHTS):
        fade = _fade(cell, footprint, 1.5, 3.0)
        if np.any(fade > 0):
            inv = 1.0 / cell
            n = _lookup(noise, s * inv + (ou + 11.3 * (k + 1)), t * inv + (ov + 27.1 * (k + 1)))
            n -= 0.5
            n *= fade
            n *= 2.0 * weight
            detail += n
        cell = cell * _LACUNARITY
    detail *= hits.get("detail_amp")
    detail += 1.0
    bright *= np.clip(detail, 0.3, 1.7, out=detail)

    out = np.empty((len(x), 3), dtype=np.float32)
    for c in range(3):
        a = hits.get(f"colour_a{c}")
        channel = a + mix * (hits.get(f"colour_b{c}") - a)
        channel += value * (hits.get(f"colour_c{c}") - channel)
        channel *= bright
        out[:, c] = channel
    return out


def _edge_distance(u: np.ndarray) -> np.ndarray:
    """Distance (in cells) of ``u`` from the nearest integer."""
    f = u - np.floor(u)
    return np.minimum(f, 1.0 - f)


PatternResult = tuple[np.ndarray, np.ndarray]  # pattern weight in [0, 1], brightness factor


def _stripes(h: _Hits, scene: SyntheticScene) -> PatternResult:
    """Soft stripes along the material direction, their phase warped by noise."""
    period = h.get("period")
    inv = 1.0 / (2.5 * period)
    warp = _lookup(scene.noise, h.s * inv + h.ov, h.t * inv + h.ow)
    u = h.along() / period + 0.8 * warp
    value = np.clip(0.5 + 1.2 * np.sin(2.0 * np.pi * u), 0.0, 1.0)
    fade = _fade(period, h.footprint, 3.0, 6.0)
    return 0.5 + (value - 0.5) * fade, np.ones_like(value)


def _tiles(h: _Hits, scene: SyntheticScene) -> PatternResult:
    """A checkerboard of tiles, each with its own brightness."""
    period = h.get("period")
    su, tv = h.s / period + h.ou, h.t / period + h.ov
    i, j = np.floor(su), np.floor(tv)
    parity = (i + j) % 2.0
    edge = np.minimum(_edge_distance(su), _edge_distance(tv)) * period
    value = 0.5 + (parity - 0.5) * _smoothstep(0.0, 1.0, edge / h.footprint)
    tint = _cell_value(scene.lattice, i, j, h.ow)
    fade = _fade(period, h.footprint, 2.0, 4.0)
    return 0.5 + (value - 0.5) * fade, 1.0 + 0.5 * (tint - 0.5) * fade


def _bricks(h: _Hits, scene: SyntheticScene) -> PatternResult:
    """Staggered bricks of random brightness with mortar lines (the pattern colour)."""
    period = h.get("period")
    fp = h.footprint
    tv = h.t / period + h.ov
    row = np.floor(tv)
    su = h.s / (2.0 * period) + 0.5 * row + h.ou
    col = np.floor(su)
    edge = np.minimum(_edge_distance(su) * 2.0 * period, _edge_distance(tv) * period)
    mortar = 0.08 * period
    value = 1.0 - _smoothstep(0.0, 1.0, (edge - mortar + fp) / (2.0 * fp))
    tint = _cell_value(scene.lattice, col, row, h.ow + 3.0)
    fade = _fade(period, fp, 2.0, 4.0)
    coverage = 0.16  # mean mortar fraction, what a blurred wall shows
    return coverage + (value - coverage) * fade, 1.0 + 0.5 * (tint - 0.5) * fade


def _spots(h: _Hits, scene: SyntheticScene) -> PatternResult:
    """Blobs where the noise is high."""
    period = h.get("period")
    inv = 1.0 / period
    n = _lookup(scene.noise, h.s * inv + h.ow, h.t * inv + h.ou)
    value = _smoothstep(0.56, 0.7, n)
    fade = _fade(period, h.footprint, 2.0, 4.0)
    mean = 0.2
    return mean + (value - mean) * fade, np.ones_like(value)


def _marble(h: _Hits, scene: SyntheticScene) -> PatternResult:
    """Thin veins along a noise-warped direction."""
    period = h.get("period")
    inv = 1.0 / period
    n1 = _lookup(scene.noise, h.s * inv + h.ov, h.t * inv + h.ou)
    n2 = _lookup(scene.noise, h.s * (2.0 * inv) + h.ow, h.t * (2.0 * inv) + h.ov)
    u = h.along() / period + 2.0 * n1 + 0.8 * n2
    value = (0.5 + 0.5 * np.sin(2.0 * np.pi * u)) ** 4
    fade = _fade(period, h.footprint, 4.0, 8.0)
    mean = 0.27  # mean of the veins
    return mean + (value - mean) * fade, np.ones_like(value)


def _planks(h: _Hits, scene: SyntheticScene) -> PatternResult:
    """Floor boards: staggered planks with wood grain and dark seams."""
    period = h.get("period")
    fp = h.footprint
    tv = h.t / period + h.ov
    row = np.floor(tv)
    su = h.s / (7.0 * period) + 0.37 * row + h.ou
    plank = np.floor(su)
    grain_noise = _lookup(scene.noise, h.s * (1.5 / period) + h.ow, tv * 4.0 + 13.7 * plank)
    grain = (0.5 + 0.5 * np.sin(2.0 * np.pi * (tv * 5.0 + 2.0 * grain_noise))) ** 2
    grain_fade = _fade(period / 5.0, fp, 2.0, 4.0)
    value = 0.4 * (0.375 + (grain - 0.375) * grain_fade)
    edge = np.minimum(_edge_distance(su) * 7.0 * period, _edge_distance(tv) * period)
    seam = 1.0 - _smoothstep(0.0, 1.0, (edge - 0.004 + fp) / (2.0 * fp))
    fade = _fade(period, fp, 2.0, 4.0)
    value = np.maximum(value, seam * fade)
    tint = _cell_value(scene.lattice, plank, row, h.ow + 5.0)
    return value, 1.0 + 0.45 * (tint - 0.5) * fade


_PATTERN_FUNCS = {
    Pattern.STRIPES: _stripes,
    Pattern.TILES: _tiles,
    Pattern.BRICKS: _bricks,
    Pattern.SPOTS: _spots,
    Pattern.MARBLE: _marble,
    Pattern.PLANKS: _planks,
}
