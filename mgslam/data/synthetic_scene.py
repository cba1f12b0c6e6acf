"""The synthetic room's data: its materials and built scene, and the builder that makes them.

The room spans x in [-4, 4], y in [-3, 3] and z in [0, 3] metres (z up, floor at z = 0).
Furniture stands along the walls (no deeper than ``WALL_ZONE`` from them, corners left free)
and on a small island around the room centre; camera paths run in the free ring between.
``mgslam.data.synthetic_room.build_scene`` lays the room out, ``mgslam.data.synthetic_render``
ray-casts and shades it.
"""

from __future__ import annotations

import colorsys
from dataclasses import dataclass, field
from enum import IntEnum
from typing import Any

import numpy as np
import open3d as o3d

ROOM_MIN = np.array([-4.0, -3.0, 0.0])
ROOM_MAX = np.array([4.0, 3.0, 3.0])
WALL_ZONE = 0.55  # metres: furniture along a wall never reaches further into the room
CORNER_FREE = 0.6  # metres of every wall kept free of furniture at both ends
LATTICE = 256  # value-noise lattice cells per side (periodic)
TEXELS = 8  # noise image texels per lattice cell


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


# ----------------------------------------------------------------------------- building


def _colour(hue: float, saturation: float, luminance: float) -> np.ndarray:
    """An RGB colour of the given hue and saturation scaled to about ``luminance``."""
    rgb = np.array(colorsys.hsv_to_rgb(hue % 1.0, saturation, 1.0))
    lum = float(rgb @ np.array([0.299, 0.587, 0.114]))
    return np.clip(rgb * luminance / max(lum, 1e-3), 0.0, 1.0)


class SceneBuilder:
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
                "offset": rng.uniform(0.0, LATTICE, 3),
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
