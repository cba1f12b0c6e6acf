"""A procedurally textured indoor room and its CPU ray-cast renderer (open3d RaycastingScene).

The room spans x in [-4, 4], y in [-3, 3] and z in [0, 3] metres (z up, floor at z = 0).
Furniture stands along the walls (no deeper than ``WALL_ZONE`` from them, corners left free)
and on a small island around the room centre; camera paths run in the free ring between.
Every surface carries a procedural texture evaluated at the 3D hit point (in the plane across
the dominant axis of its face normal): a per-material mix of two colours by smooth noise, one
pattern (stripes, tiles, bricks, spots, marble or planks) and five octaves of detail noise,
each octave and pattern faded to its mean where the pixel footprint would alias it. The noise
is a periodic cubic B-spline through a 256 x 256 random lattice, tabulated once per scene and
looked up with cv2.remap (fast: a 640x480 frame takes about 0.15 s). Shading is Lambertian
(three directional lights plus ambient, no shadows), so a surface point has the same colour
from every view: the renders are photometrically consistent with their depth and poses.
"""

from __future__ import annotations

import colorsys
import functools
from dataclasses import dataclass, field
from enum import IntEnum
from typing import Any

import cv2
import numpy as np
import open3d as o3d

from mgslam.camera import Intrinsics

ROOM_MIN = np.array([-4.0, -3.0, 0.0])
ROOM_MAX = np.array([4.0, 3.0, 3.0])
WALL_ZONE = 0.55  # metres: furniture along a wall never reaches further into the room
CORNER_FREE = 0.6  # metres of every wall kept free of furniture at both ends

_LATTICE = 256  # value-noise lattice cells per side (periodic)
_TEXELS = 8  # noise image texels per lattice cell
_NOISE_SIZE = _LATTICE * _TEXELS
_ROW = 1024  # cv2.remap maps are laid out in rows of this many points
_LIGHTS = np.array([[0.35, 0.25, 0.90], [-0.60, -0.45, 0.35], [0.30, -0.80, -0.30]])
_LIGHTS /= np.linalg.norm(_LIGHTS, axis=1, keepdims=True)
_LIGHT_GAIN = np.array([0.45, 0.30, 0.15], dtype=np.float32)
_AMBIENT = 0.40
_DETAIL_WEIGHTS = (0.45, 0.42, 0.38, 0.34, 0.30)  # finest octave first
_LACUNARITY = 1.93  # not 2, so the octaves' lattice periods do not line up


class Pattern(IntEnum):
    """The pattern a material lays over its base colour."""

    PLAIN = 0
    STRIPES = 1
    TILES = 2
    BRICKS = 3
    SPOTS = 4
    MARBLE = 5
    PLANKS = 6


_SOLID = (Pattern.PLAIN, Pattern.STRIPES, Pattern.SPOTS, Pattern.MARBLE)  # fine on curved ones
_PERIOD = {
    Pattern.PLAIN: (0.1, 0.2),
    Pattern.STRIPES: (0.04, 0.12),
    Pattern.TILES: (0.10, 0.30),
    Pattern.BRICKS: (0.06, 0.12),
    Pattern.SPOTS: (0.05, 0.15),
    Pattern.MARBLE: (0.15, 0.40),
    Pattern.PLANKS: (0.12, 0.20),
}


@dataclass
class Materials:
    """Per-material texture parameters, one row per material."""

    colour_a: np.ndarray  # (M, 3) base colour, RGB in [0, 1]
    colour_b: np.ndarray  # (M, 3) second base colour, mixed in by coarse noise
    colour_c: np.ndarray  # (M, 3) pattern colour
    offset: np.ndarray  # (M, 3) where in noise space the material samples
    base_inv_cell: np.ndarray  # (M,) 1 / cell size (m) of the colour-mixing noise
    pattern: np.ndarray  # (M,) Pattern values
    period: np.ndarray  # (M,) pattern scale in metres
    direction: np.ndarray  # (M, 3) unit vector of stripes and marble veins
    strength: np.ndarray  # (M,) how far the pattern pulls towards colour_c
    detail_amp: np.ndarray  # (M,) brightness modulation of the detail octaves
    detail_cell: np.ndarray  # (M,) finest detail octave's cell size in metres

    def __len__(self) -> int:
        return len(self.pattern)

    def columns(self) -> dict[str, np.ndarray]:
        """Every parameter as a 1-D (M,) array (vector ones split per component), for gathers."""
        out: dict[str, np.ndarray] = {}
        for name in ("colour_a", "colour_b", "colour_c", "offset", "direction"):
            values = getattr(self, name)
            for k in range(3):
                out[f"{name}{k}"] = np.ascontiguousarray(values[:, k], dtype=np.float32)
        for name in ("base_inv_cell", "period", "strength", "detail_amp", "detail_cell"):
            out[name] = np.asarray(getattr(self, name), dtype=np.float32)
        out["pattern"] = np.asarray(self.pattern, dtype=np.int8)
        return out


@dataclass
class SyntheticScene:
    """A built room: the ray caster plus per-triangle data the shader needs."""

    seed: int
    raycaster: Any  # open3d.t.geometry.RaycastingScene
    tri_material: np.ndarray  # (T,) material of each triangle
    tri_normals: np.ndarray  # (T, 3, 3) shading normal at each corner
    tri_smooth: np.ndarray  # (T,) bool: corner normals differ (curved surface)
    tri_axis: np.ndarray  # (T,) dominant axis of the face normal (planar texture coordinates)
    materials: Materials
    obstacles: np.ndarray  # (K, 2, 3) axis-aligned bounds (min, max) cameras must keep clear of
    obstacle_names: list[str]
    lattice: np.ndarray  # (256, 256) random values in [0, 1): one per lattice cell
    noise: np.ndarray  # (2048, 2048) periodic smooth noise over that lattice, 8 texels a cell
    params: dict[str, np.ndarray] = field(default_factory=dict)  # materials.columns()

    def __post_init__(self) -> None:
        if not self.params:
            self.params = self.materials.columns()

    @property
    def room(self) -> np.ndarray:
        """(2, 3) bounds of the room's interior."""
        return np.stack([ROOM_MIN, ROOM_MAX])

    def clearance(self, points: np.ndarray) -> np.ndarray:
        """Distance of each point (N, 3) to the nearest obstacle's bounding box."""
        p = np.asarray(points, dtype=np.float64)[:, None, :]
        lo, hi = self.obstacles[None, :, 0], self.obstacles[None, :, 1]
        gap = np.maximum(np.maximum(lo - p, p - hi), 0.0)
        return np.linalg.norm(gap, axis=2).min(axis=1)


# ----------------------------------------------------------------------------- scene building


def _colour(hue: float, saturation: float, luminance: float) -> np.ndarray:
    """An RGB colour of the given hue and saturation scaled to about ``luminance``."""
    rgb = np.array(colorsys.hsv_to_rgb(hue % 1.0, saturation, 1.0))
    lum = float(rgb @ np.array([0.299, 0.587, 0.114]))
    return np.clip(rgb * luminance / max(lum, 1e-3), 0.0, 1.0)


class _Builder:
    """Accumulates triangles, their materials and shading normals, and the obstacles."""

    def __init__(self, rng: np.random.Generator):
        self.rng = rng
        self.vertices: list[np.ndarray] = []
        self.triangles: list[np.ndarray] = []
        self.normals: list[np.ndarray] = []
        self.tri_mats: list[np.ndarray] = []
        self.count = 0
        self.mats: list[dict[str, Any]] = []
        self.obstacles: list[np.ndarray] = []
        self.obstacle_names: list[str] = []

    # materials ---------------------------------------------------------------------------
    def material(
        self,
        pattern: Pattern | None = None,
        *,
        curved: bool = False,
        light: bool = False,
        vivid: bool = False,
    ) -> int:
        """A new material with a random palette; ``pattern`` random where None."""
        rng = self.rng
        if pattern is None:
            choices = _SOLID if curved else tuple(Pattern)
            pattern = Pattern(choices[int(rng.integers(len(choices)))])
        hue = float(rng.random())
        sat = float(rng.uniform(0.5, 0.9) if vivid else rng.uniform(0.15, 0.7))
        lum_a = float(rng.uniform(0.62, 0.8) if light else rng.uniform(0.3, 0.72))
        lum_b = lum_a + float(rng.choice([-1.0, 1.0]) * rng.uniform(0.12, 0.22))
        lum_b = float(np.clip(lum_b, 0.15, 0.9))
        mid = 0.5 * (lum_a + lum_b)
        lum_c = float(rng.uniform(0.08, 0.28) if mid > 0.5 else rng.uniform(0.7, 0.95))
        lo, hi = _PERIOD[pattern]
        direction = rng.normal(size=3)
        self.mats.append(
            {
                "colour_a": _colour(hue, sat, lum_a),
                "colour_b": _colour(
                    hue + rng.uniform(-0.12, 0.12), sat * rng.uniform(0.6, 1.2), lum_b
                ),
                "colour_c": _colour(
                    hue + 0.5 + rng.uniform(-0.2, 0.2), rng.uniform(0.3, 0.9), lum_c
                ),
                "offset": rng.uniform(0.0, _LATTICE, 3),
                "base_inv_cell": 1.0 / rng.uniform(0.25, 0.7),
                "pattern": int(pattern),
                "period": rng.uniform(lo, hi),
                "direction": direction / np.linalg.norm(direction),
                "strength": rng.uniform(0.85, 1.0) if vivid else rng.uniform(0.6, 0.95),
                "detail_amp": rng.uniform(0.75, 1.05),
                "detail_cell": rng.uniform(0.012, 0.022),
            }
        )
        return len(self.mats) - 1

    def materials(self) -> Materials:
        """The materials so far as arrays."""

        def col(key: str, dtype: type = np.float32) -> np.ndarray:
            return np.asarray([m[key] for m in self.mats], dtype=dtype)

        return Materials(
            colour_a=col("colour_a"),
            colour_b=col("colour_b"),
            colour_c=col("colour_c"),
            offset=col("offset"),
            base_inv_cell=col("base_inv_cell"),
            pattern=col("pattern", np.int8),
            period=col("period"),
            direction=col("direction"),
            strength=col("strength"),
            detail_amp=col("detail_amp"),
            detail_cell=col("detail_cell"),
        )

    # geometry ----------------------------------------------------------------------------
    def _add(
        self, vertices: np.ndarray, triangles: np.ndarray, normals: np.ndarray, mat: int
    ) -> None:
        """Append a mesh: vertices, triangles, per-corner normals (T, 3, 3), material."""
        self.vertices.append(np.asarray(vertices, dtype=np.float64))
        self.triangles.append(np.asarray(triangles, dtype=np.int64) + self.count)
        self.normals.append(np.asarray(normals, dtype=np.float64))
        self.tri_mats.append(np.full(len(triangles), mat, dtype=np.int32))
        self.count += len(vertices)

    def _obstacle(self, lo: np.ndarray, hi: np.ndarray, name: str | None) -> None:
        """Record the bounds as an obstacle named ``name`` (none where None)."""
        if name is not None:
            self.obstacles.append(np.stack([lo, hi]).astype(np.float64))
            self.obstacle_names.append(name)

    def box(self, lo: Any, hi: Any, mat: int, name: str | None = None) -> None:
        """An axis-aligned box; an obstacle where ``name`` is given."""
        lo, hi = np.minimum(lo, hi).astype(float), np.maximum(lo, hi).astype(float)
        mesh = o3d.geometry.TriangleMesh.create_box(*(hi - lo))
        mesh.translate(lo)
        v, t = np.asarray(mesh.vertices), np.asarray(mesh.triangles)
        face = _face_normals(v, t)
        self._add(v, t, np.repeat(face[:, None, :], 3, axis=1), mat)
        self._obstacle(lo, hi, name)

    def cylinder(
        self, cx: float, cy: float, z0: float, z1: float, radius: float, mat: int, name: str | None
    ) -> None:
        """A vertical cylinder with smooth sides and flat caps."""
        mesh = o3d.geometry.TriangleMesh.create_cylinder(radius, z1 - z0, resolution=48, split=1)
        mesh.translate((cx, cy, 0.5 * (z0 + z1)))
        v, t = np.asarray(mesh.vertices), np.asarray(mesh.triangles)
        face = _face_normals(v, t)
        corners = v[t]
        radial = corners - np.array([cx, cy, 0.0])
        radial[..., 2] = 0.0
        radial /= np.maximum(np.linalg.norm(radial, axis=2, keepdims=True), 1e-9)
        cap = np.abs(face[:, 2]) > 0.99
        normals = np.where(cap[:, None, None], face[:, None, :], radial)
        self._add(v, t, normals, mat)
        r = np.array([radius, radius, 0.0])
        self._obstacle(np.array([cx, cy, z0]) - r, np.array([cx, cy, z1]) + r, name)

    def sphere(self, centre: Any, radius: float, mat: int, name: str | None) -> None:
        """A smooth-shaded sphere."""
        centre = np.asarray(centre, dtype=float)
        mesh = o3d.geometry.TriangleMesh.create_sphere(radius, resolution=24)
        mesh.translate(centre)
        v, t = np.asarray(mesh.vertices), np.asarray(mesh.triangles)
        normals = (v[t] - centre) / radius
        self._add(v, t, normals, mat)
        self._obstacle(centre - radius, centre + radius, name)

    def quad(self, corners: np.ndarray, mat: int) -> None:
        """A flat quadrilateral from four corners in order."""
        t = np.array([[0, 1, 2], [0, 2, 3]])
        face = _face_normals(corners, t)
        self._add(corners, t, np.repeat(face[:, None, :], 3, axis=1), mat)

    def build(self, seed: int, lattice: np.ndarray, noise: np.ndarray) -> SyntheticScene:
        """The finished scene: one merged mesh in an open3d ray caster."""
        vertices = np.concatenate(self.vertices)
        triangles = np.concatenate(self.triangles)
        normals = np.concatenate(self.normals)
        normals /= np.maximum(np.linalg.norm(normals, axis=2, keepdims=True), 1e-9)
        face = _face_normals(vertices, triangles)
        raycaster = o3d.t.geometry.RaycastingScene()
        raycaster.add_triangles(
            o3d.core.Tensor(vertices.astype(np.float32)),
            o3d.core.Tensor(triangles.astype(np.uint32)),
        )
        return SyntheticScene(
            seed=seed,
            raycaster=raycaster,
            tri_material=np.concatenate(self.tri_mats),
            tri_normals=normals.astype(np.float32),
            tri_smooth=np.abs(normals - normals[:, :1]).max(axis=(1, 2)) > 1e-6,
            tri_axis=np.argmax(np.abs(face), axis=1).astype(np.int8),
            materials=self.materials(),
            obstacles=np.asarray(self.obstacles).reshape(-1, 2, 3),
            obstacle_names=list(self.obstacle_names),
            lattice=lattice,
            noise=noise,
        )


def _face_normals(vertices: np.ndarray, triangles: np.ndarray) -> np.ndarray:
    """Unit normals (T, 3) of the triangles."""
    c = vertices[triangles]
    n = np.cross(c[:, 1] - c[:, 0], c[:, 2] - c[:, 0])
    return n / np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12)


@dataclass(frozen=True)
class _Wall:
    """A wall's frame: ``origin`` + s * ``along`` + d * ``inward`` for s in [0, length]."""

    name: str
    origin: np.ndarray
    along: np.ndarray
    inward: np.ndarray
    length: float

    def bounds(self, s0: float, s1: float, d0: float, d1: float, z0: float, z1: float) -> tuple:
        """World bounds (lo, hi) of a box given in wall coordinates."""
        a = self.origin + s0 * self.along + d0 * self.inward
        b = self.origin + s1 * self.along + d1 * self.inward
        lo = np.array([min(a[0], b[0]), min(a[1], b[1]), z0])
        hi = np.array([max(a[0], b[0]), max(a[1], b[1]), z1])
        return lo, hi

    def point(self, s: float, d: float) -> np.ndarray:
        """World (x, y) of wall coordinates (s, d)."""
        return self.origin + s * self.along + d * self.inward


def _walls() -> list[_Wall]:
    """The four walls, counter-clockwise from the south (y = -3) one."""
    x0, y0 = ROOM_MIN[:2]
    x1, y1 = ROOM_MAX[:2]
    lx, ly = x1 - x0, y1 - y0
    return [
        _Wall("south", np.array([x0, y0]), np.array([1.0, 0.0]), np.array([0.0, 1.0]), lx),
        _Wall("east", np.array([x1, y0]), np.array([0.0, 1.0]), np.array([-1.0, 0.0]), ly),
        _Wall("north", np.array([x1, y1]), np.array([-1.0, 0.0]), np.array([0.0, -1.0]), lx),
        _Wall("west", np.array([x0, y1]), np.array([0.0, -1.0]), np.array([1.0, 0.0]), ly),
    ]


def _room_shell(b: _Builder) -> None:
    """Floor, ceiling and four walls, each with its own material."""
    (x0, y0, z0), (x1, y1, z1) = ROOM_MIN, ROOM_MAX
    rng = b.rng
    floor_pattern = Pattern.PLANKS if rng.random() < 0.6 else Pattern.TILES
    b.quad(
        np.array([[x0, y0, z0], [x1, y0, z0], [x1, y1, z0], [x0, y1, z0]]),
        b.material(floor_pattern),
    )
    ceiling = Pattern.SPOTS if rng.random() < 0.5 else Pattern.MARBLE
    b.quad(
        np.array([[x0, y0, z1], [x0, y1, z1], [x1, y1, z1], [x1, y0, z1]]),
        b.material(ceiling, light=True),
    )
    kinds = [Pattern.STRIPES, Pattern.BRICKS, Pattern.TILES, Pattern.MARBLE, Pattern.SPOTS]
    order = rng.permutation(len(kinds))[:4]
    for wall, k in zip(_walls(), order, strict=True):
        a, c = wall.point(0.0, 0.0), wall.point(wall.length, 0.0)
        corners = np.array([[a[0], a[1], z0], [c[0], c[1], z0], [c[0], c[1], z1], [a[0], a[1], z1]])
        b.quad(corners, b.material(kinds[int(k)]))


def _bookshelf(b: _Builder, wall: _Wall, s0: float, width: float, books: list[int]) -> float:
    """An open bookshelf of boards filled with books; returns its height."""
    rng = b.rng
    height = float(rng.uniform(1.6, 2.1))
    depth = float(rng.uniform(0.3, 0.4))
    s1 = s0 + width
    wood = b.material(rng.choice([Pattern.PLANKS, Pattern.STRIPES, Pattern.PLAIN]))
    t = 0.03
    b.box(*wall.bounds(s0, s0 + t, 0.0, depth, 0.0, height), wood)
    b.box(*wall.bounds(s1 - t, s1, 0.0, depth, 0.0, height), wood)
    b.box(*wall.bounds(s0 + t, s1 - t, 0.0, 0.02, 0.0, height), b.material(curved=True))
    levels = int(rng.integers(4, 6))
    boards = np.linspace(0.0, height - t, levels + 1)
    for z in boards:
        b.box(*wall.bounds(s0 + t, s1 - t, 0.02, depth, z, z + t), wood)
    for z_lo, z_hi in zip(boards[:-1], boards[1:], strict=True):
        s = s0 + t + float(rng.uniform(0.0, 0.05))
        room = z_hi - z_lo - t
        while True:
            w = float(rng.uniform(0.02, 0.07))
            if s + w > s1 - t - 0.005:
                break
            if rng.random() < 0.12:  # a gap in the row
                s += float(rng.uniform(0.03, 0.12))
                continue
            h = float(rng.uniform(0.5, 0.92)) * room
            d = float(rng.uniform(0.15, depth - 0.04))
            mat = books[int(rng.integers(len(books)))]
            b.box(*wall.bounds(s, s + w, 0.02, 0.02 + d, z_lo + t, z_lo + t + h), mat)
            s += w + float(rng.uniform(0.0, 0.004))
    b._obstacle(*wall.bounds(s0, s1, 0.0, depth, 0.0, height), f"bookshelf ({wall.name} wall)")
    return height


def _cabinet(b: _Builder, wall: _Wall, s0: float, width: float, tall: bool) -> float:
    """A cabinet (with a thing on top) or a tall wardrobe; returns its top height."""
    rng = b.rng
    height = float(rng.uniform(1.8, 2.2) if tall else rng.uniform(0.7, 1.1))
    depth = float(rng.uniform(0.4, 0.5))
    name = f"{'wardrobe' if tall else 'cabinet'} ({wall.name} wall)"
    b.box(*wall.bounds(s0, s0 + width, 0.0, depth, 0.0, height), b.material(), name)
    # a door or drawer front: a thin panel of its own texture
    inset = 0.04
    b.box(
        *wall.bounds(s0 + inset, s0 + width - inset, depth, depth + 0.015, inset, height - inset),
        b.material(),
        None,
    )
    top = height
    if not tall:
        mid = s0 + width * float(rng.uniform(0.3, 0.7))
        cx, cy = wall.point(mid, depth * 0.5)
        kind = int(rng.integers(3))
        if kind == 0:
            r = float(rng.uniform(0.08, 0.15))
            b.sphere((cx, cy, height + r), r, b.material(curved=True), f"ball ({wall.name} wall)")
            top = height + 2 * r
        elif kind == 1:
            r, h = float(rng.uniform(0.06, 0.1)), float(rng.uniform(0.2, 0.35))
            b.cylinder(
                cx, cy, height, height + h, r, b.material(curved=True), f"vase ({wall.name} wall)"
            )
            top = height + h
        else:
            h = float(rng.uniform(0.1, 0.3))
            lo, hi = wall.bounds(mid - 0.12, mid + 0.12, 0.08, depth - 0.05, height, height + h)
            b.box(lo, hi, b.material(), f"box ({wall.name} wall)")
            top = height + h
    return top


def _desk(b: _Builder, wall: _Wall, s0: float, width: float) -> float:
    """A desk on four legs with a screen on it; returns the screen top height."""
    rng = b.rng
    depth, height = 0.52, float(rng.uniform(0.72, 0.78))
    s1 = s0 + width
    top = b.material(rng.choice([Pattern.PLANKS, Pattern.MARBLE, Pattern.PLAIN]))
    b.box(*wall.bounds(s0, s1, 0.0, depth, height - 0.04, height), top)
    legs = b.material(curved=True)
    for s in (s0 + 0.02, s1 - 0.07):
        for d in (0.02, depth - 0.07):
            b.box(*wall.bounds(s, s + 0.05, d, d + 0.05, 0.0, height - 0.04), legs)
    mid = s0 + width * float(rng.uniform(0.35, 0.65))
    screen_h = float(rng.uniform(0.3, 0.4))
    b.box(
        *wall.bounds(mid - 0.28, mid + 0.28, 0.12, 0.15, height + 0.12, height + 0.12 + screen_h),
        b.material(vivid=True),
    )
    cx, cy = wall.point(mid, 0.135)
    b.cylinder(cx, cy, height, height + 0.13, 0.03, b.material(curved=True), None)
    b._obstacle(
        *wall.bounds(s0, s1, 0.0, depth, 0.0, height + 0.12 + screen_h), f"desk ({wall.name} wall)"
    )
    return height + 0.12 + screen_h


def _plant(b: _Builder, wall: _Wall, s0: float, width: float) -> float:
    """A pot with a round plant in it; returns its top height."""
    rng = b.rng
    r_pot, h_pot = float(rng.uniform(0.13, 0.18)), float(rng.uniform(0.3, 0.45))
    r_leaf = float(min(rng.uniform(0.22, 0.27), 0.5 * width))
    cx, cy = wall.point(s0 + 0.5 * width, WALL_ZONE - r_leaf - 0.02)
    b.cylinder(cx, cy, 0.0, h_pot, r_pot, b.material(curved=True), f"plant pot ({wall.name} wall)")
    b.sphere(
        (cx, cy, h_pot + r_leaf * 0.8),
        r_leaf,
        b.material(Pattern.SPOTS, vivid=True),
        f"plant ({wall.name} wall)",
    )
    return h_pot + 1.8 * r_leaf


def _furnish_wall(
    b: _Builder, wall: _Wall, books: list[int], door: bool
) -> list[tuple[float, float, float]]:
    """Furniture along one wall; returns the occupied spans (s0, s1, top height)."""
    rng = b.rng
    spans: list[tuple[float, float, float]] = []
    end = wall.length - CORNER_FREE
    door_span = (np.inf, np.inf)
    if door:
        s = float(rng.uniform(CORNER_FREE + 0.2, end - 1.1))
        door_span = (s, s + 0.9)
        b.box(
            *wall.bounds(s, s + 0.9, 0.0, 0.03, 0.0, 2.05),
            b.material(Pattern.PLANKS),
            f"door ({wall.name} wall)",
        )
        spans.append((s, s + 0.9, 2.05))
    s = CORNER_FREE + float(rng.uniform(0.0, 0.3))
    kinds = ["shelf", "cabinet", "desk", "plant", "wardrobe"]
    widths = {
        "shelf": (0.8, 1.3),
        "cabinet": (0.6, 1.2),
        "desk": (1.0, 1.4),
        "plant": (0.5, 0.6),
        "wardrobe": (0.8, 1.2),
    }
    while True:
        kind = kinds[int(rng.choice(len(kinds), p=[0.3, 0.25, 0.2, 0.15, 0.1]))]
        width = float(rng.uniform(*widths[kind]))
        if s + width > end:
            if width > 0.7 and s + 0.6 < end:
                continue  # try a narrower item
            break
        if s + width > door_span[0] - 0.1 and s < door_span[1] + 0.1:
            s = door_span[1] + 0.15
            continue
        if kind == "shelf":
            top = _bookshelf(b, wall, s, width, books)
        elif kind == "cabinet":
            top = _cabinet(b, wall, s, width, tall=False)
        elif kind == "wardrobe":
            top = _cabinet(b, wall, s, width, tall=True)
        elif kind == "desk":
            top = _desk(b, wall, s, width)
        else:
            top = _plant(b, wall, s, width)
        spans.append((s, s + width, top))
        s += width + float(rng.uniform(0.1, 0.5))
    return spans


def _posters(b: _Builder, wall: _Wall, spans: list[tuple[float, float, float]]) -> None:
    """Flat pictures on the wall above (or between) the furniture."""
    rng = b.rng
    placed: list[tuple[float, float]] = []
    for _ in range(12):
        if len(placed) >= 3:
            break
        w = float(rng.uniform(0.5, 1.1))
        s0 = float(rng.uniform(0.3, wall.length - 0.3 - w))
        s1 = s0 + w
        if any(s0 < p1 + 0.2 and s1 > p0 - 0.2 for p0, p1 in placed):
            continue
        below = max([top for a, c, top in spans if a < s1 and c > s0], default=0.6)
        z0 = max(below + 0.15, float(rng.uniform(1.0, 1.5)))
        h = float(rng.uniform(0.4, 0.9))
        if z0 + h > ROOM_MAX[2] - 0.2:
            continue
        mat = b.material(
            rng.choice([Pattern.TILES, Pattern.SPOTS, Pattern.STRIPES, Pattern.MARBLE]), vivid=True
        )
        b.box(*wall.bounds(s0, s1, 0.0, 0.012, z0, z0 + h), mat)
        placed.append((s0, s1))


def _island(b: _Builder) -> None:
    """The table in the middle of the room with things on it, stools and a lamp."""
    rng = b.rng
    cx, cy = float(rng.uniform(-0.1, 0.1)), float(rng.uniform(-0.05, 0.05))
    hx, hy = float(rng.uniform(0.55, 0.7)), float(rng.uniform(0.32, 0.4))
    height = float(rng.uniform(0.72, 0.78))
    rug = b.material(rng.choice([Pattern.TILES, Pattern.STRIPES, Pattern.MARBLE]), vivid=True)
    b.box((cx - hx - 0.6, cy - hy - 0.45, 0.0), (cx + hx + 0.6, cy + hy + 0.45, 0.006), rug)
    top = b.material(rng.choice([Pattern.PLANKS, Pattern.MARBLE, Pattern.TILES]))
    b.box((cx - hx, cy - hy, height - 0.04), (cx + hx, cy + hy, height), top, "table")
    legs = b.material(curved=True)
    for sx in (-1, 1):
        for sy in (-1, 1):
            x, y = cx + sx * (hx - 0.06), cy + sy * (hy - 0.06)
            b.cylinder(x, y, 0.0, height - 0.04, 0.03, legs, "table leg")
    # things on the table, kept apart
    placed: list[tuple[float, float, float]] = []
    for _ in range(30):
        if len(placed) >= int(rng.integers(3, 6)):
            break
        kind = int(rng.integers(3))
        r = float(rng.uniform(0.06, 0.13))
        x = float(rng.uniform(cx - hx + r + 0.03, cx + hx - r - 0.03))
        y = float(rng.uniform(cy - hy + r + 0.03, cy + hy - r - 0.03))
        if any(np.hypot(x - px, y - py) < r + pr + 0.04 for px, py, pr in placed):
            continue
        placed.append((x, y, r))
        if kind == 0:
            b.sphere((x, y, height + r), r, b.material(curved=True, vivid=True), "ball on table")
        elif kind == 1:
            h = float(rng.uniform(0.1, 0.35))
            b.cylinder(x, y, height, height + h, r * 0.8, b.material(curved=True), "jar on table")
        else:
            h = float(rng.uniform(0.05, 0.3))
            b.box(
                (x - r, y - r * 0.8, height),
                (x + r, y + r * 0.8, height + h),
                b.material(),
                "box on table",
            )
    stool = b.material(curved=True)
    for sx in (-1, 1):
        x, y = cx + sx * (hx + 0.3), cy + float(rng.uniform(-0.1, 0.1))
        b.cylinder(x, y, 0.0, 0.45, 0.17, stool, "stool")
    lx, ly = cx + float(rng.uniform(-0.3, 0.3)), cy + float(rng.choice([-1, 1])) * (hy + 0.28)
    b.cylinder(lx, ly, 0.0, 0.03, 0.14, legs, "lamp foot")
    b.cylinder(lx, ly, 0.03, 1.45, 0.02, legs, "lamp pole")
    b.sphere((lx, ly, 1.58), 0.15, b.material(Pattern.SPOTS, curved=True, light=True), "lamp shade")


def _ceiling_panels(b: _Builder) -> None:
    """Two flat light panels just under the ceiling."""
    rng = b.rng
    mat = b.material(Pattern.PLAIN, light=True)
    for x in (-2.0, 2.0):
        y = float(rng.uniform(-0.8, 0.8))
        b.box((x - 0.6, y - 0.3, ROOM_MAX[2] - 0.03), (x + 0.6, y + 0.3, ROOM_MAX[2]), mat)


def _noise_image(lattice: np.ndarray) -> np.ndarray:
    """Periodic cubic B-spline noise through ``lattice``, sampled 8 times per cell.

    Normalised to mean 0.5 and standard deviation 0.17, clipped to [0, 1]; looked up with
    bilinear interpolation it is a smooth, band-limited 2-D noise of one cell per unit.
    """
    n = len(lattice)
    t = (np.arange(_TEXELS) / _TEXELS)[:, None]
    basis = (
        np.concatenate(
            [(1 - t) ** 3, 3 * t**3 - 6 * t**2 + 4, -3 * t**3 + 3 * t**2 + 3 * t + 1, t**3], axis=1
        )
        / 6.0
    )  # weights of cells i-1 .. i+2 for texel offset t within cell i
    spread = np.zeros((n * _TEXELS, n))
    rows = np.arange(n * _TEXELS)
    cells = rows // _TEXELS
    for k in range(4):
        spread[rows, (cells + k - 1) % n] += basis[rows % _TEXELS, k]
    image = spread @ lattice.astype(np.float64) @ spread.T
    image = (image - image.mean()) * (0.17 / image.std()) + 0.5
    return np.clip(image, 0.0, 1.0).astype(np.float32)


def build_scene(seed: int = 0) -> SyntheticScene:
    """The room for ``seed``: layout, materials and the noise lattice are all fixed by it."""
    rng = np.random.default_rng(seed)
    lattice = rng.random((_LATTICE, _LATTICE), dtype=np.float32)
    noise = _noise_image(lattice)
    b = _Builder(rng)
    _room_shell(b)
    books = [
        b.material(rng.choice([Pattern.PLAIN, Pattern.STRIPES, Pattern.SPOTS]), vivid=True)
        for _ in range(7)
    ]
    walls = _walls()
    door_wall = int(rng.integers(len(walls)))
    for i, wall in enumerate(walls):
        spans = _furnish_wall(b, wall, books, door=i == door_wall)
        _posters(b, wall, spans)
    _island(b)
    _ceiling_panels(b)
    return b.build(seed, lattice, noise)


# ----------------------------------------------------------------------------- rendering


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
        np.multiply(coord, _TEXELS, out=texel[:n])
        # wrap here: cv2.remap keeps coordinates in 16 bits
        texel -= np.floor(texel * (1.0 / _NOISE_SIZE)) * _NOISE_SIZE
        maps.append(texel.reshape(-1, _ROW))
    out = cv2.remap(noise, maps[0], maps[1], cv2.INTER_LINEAR, borderMode=cv2.BORDER_WRAP)
    return out.reshape(-1)[:n]


def _cell_value(lattice: np.ndarray, i: np.ndarray, j: np.ndarray, k: np.ndarray) -> np.ndarray:
    """A random number in [0, 1) per integer cell (i, j), varied by ``k``."""
    m = _LATTICE - 1
    kk = k.astype(np.intp)
    idx = ((i.astype(np.intp) + 17 * kk) & m) * _LATTICE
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
