"""The synthetic room's layout: walls, furniture along them, an island, ceiling panels.

``build_scene(seed)`` fixes the layout, the materials and the noise lattice by the seed.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from mgslam.data.synthetic_scene import (
    CORNER_FREE,
    LATTICE,
    ROOM_MAX,
    ROOM_MIN,
    TEXELS,
    WALL_ZONE,
    Pattern,
    SceneBuilder,
    SyntheticScene,
)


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


def _room_shell(b: SceneBuilder) -> None:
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


def _bookshelf(b: SceneBuilder, wall: _Wall, s0: float, width: float, books: list[int]) -> float:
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


def _cabinet(b: SceneBuilder, wall: _Wall, s0: float, width: float, tall: bool) -> float:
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


def _desk(b: SceneBuilder, wall: _Wall, s0: float, width: float) -> float:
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


def _plant(b: SceneBuilder, wall: _Wall, s0: float, width: float) -> float:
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
    b: SceneBuilder, wall: _Wall, books: list[int], door: bool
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


def _posters(b: SceneBuilder, wall: _Wall, spans: list[tuple[float, float, float]]) -> None:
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


def _island(b: SceneBuilder) -> None:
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


def _ceiling_panels(b: SceneBuilder) -> None:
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
    t = (np.arange(TEXELS) / TEXELS)[:, None]
    basis = (
        np.concatenate(
            [(1 - t) ** 3, 3 * t**3 - 6 * t**2 + 4, -3 * t**3 + 3 * t**2 + 3 * t + 1, t**3], axis=1
        )
        / 6.0
    )  # weights of cells i-1 .. i+2 for texel offset t within cell i
    spread = np.zeros((n * TEXELS, n))
    rows = np.arange(n * TEXELS)
    cells = rows // TEXELS
    for k in range(4):
        spread[rows, (cells + k - 1) % n] += basis[rows % TEXELS, k]
    image = spread @ lattice.astype(np.float64) @ spread.T
    image = (image - image.mean()) * (0.17 / image.std()) + 0.5
    return np.clip(image, 0.0, 1.0).astype(np.float32)


def build_scene(seed: int = 0) -> SyntheticScene:
    """The room for ``seed``: layout, materials and the noise lattice are all fixed by it."""
    rng = np.random.default_rng(seed)
    lattice = rng.random((LATTICE, LATTICE), dtype=np.float32)
    noise = _noise_image(lattice)
    b = SceneBuilder(rng)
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
