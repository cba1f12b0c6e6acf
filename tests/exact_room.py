"""A small textured room rendered with exact arithmetic: the same image bytes on every CPU.

The built-in synthetic renderer (open3d ray casting, float32 shading through numpy's and
OpenCV's SIMD kernels) makes images whose least significant bits differ between CPUs, and a
chaotic estimator (keypoint selection, RANSAC inlier sets) turns such bits into a different
result. Here every value comes from IEEE-754 operations that are correctly rounded on any
machine (+, -, *, /, floor, min, max, comparisons) and from integer hashing, applied element by
element in a fixed order: no transcendental function (the camera path is rational in time,
rotations come from unnormalized quaternions), no reduction whose order depends on the SIMD
width (matmul, sum, einsum) and no library interpolation kernel.

The room is an axis-aligned box with five boxes in it (an island, cabinets, a crate, a pillar);
every face carries tiles of hashed brightness over two octaves of value noise, faded where a
pixel would alias them, and a per-face tint and shade. Colour is the mean of 2 x 2 rays a pixel.
"""

from __future__ import annotations

import numpy as np

from mgslam.camera import Intrinsics
from mgslam.data.frame import Frame
from mgslam.trajectory import Trajectory

__all__ = ["camera_path", "frames", "intrinsics", "render"]

ROOM = (np.array([-3.2, -2.6, 0.0]), np.array([3.2, 2.6, 2.7]))
BOXES = (  # (lo, hi) in metres
    ((-0.6, -0.35, 0.0), (0.6, 0.35, 0.8)),  # island
    ((2.55, -1.4, 0.0), (3.2, 0.2, 1.9)),  # tall cabinet on the east wall
    ((-1.2, 2.1, 0.0), (0.5, 2.6, 0.9)),  # low cabinet on the north wall
    ((-3.2, 0.6, 0.0), (-2.7, 1.3, 1.2)),  # crate on the west wall
    ((-0.2, 1.2, 0.0), (0.1, 1.5, 2.7)),  # pillar
)
_TINTS = np.array(  # per surface id modulo 8: RGB multipliers
    [
        [1.0, 0.86, 0.72],
        [0.78, 0.9, 1.0],
        [0.95, 0.95, 0.8],
        [0.8, 1.0, 0.84],
        [1.0, 0.8, 0.85],
        [0.88, 0.84, 1.0],
        [1.0, 0.93, 0.6],
        [0.7, 0.92, 0.95],
    ]
)
_SHADE = (0.82, 0.7, 1.0)  # faces across x, y and z (floor and ceiling, box tops)
_MASK = np.uint64(0xFFFFFFFFFFFFFFFF)


def intrinsics(width: int = 320, height: int = 240) -> Intrinsics:
    """fx = fy = 525 at 640x480, scaled with the image, centred (as the built-in room)."""
    return Intrinsics(
        525.0 * width / 640.0, 525.0 * height / 480.0, (width - 1) / 2.0, (height - 1) / 2.0,
        width, height,
    )  # fmt: skip


def _quat_mul(a: tuple, b: tuple) -> tuple:
    aw, ax, ay, az = a
    bw, bx, by, bz = b
    return (
        aw * bw - ax * bx - ay * by - az * bz,
        aw * bx + ax * bw + ay * bz - az * by,
        aw * by - ax * bz + ay * bw + az * bx,
        aw * bz + ax * by - ay * bx + az * bw,
    )


def _rotation(q: tuple) -> np.ndarray:
    """The rotation of the unnormalized quaternion ``q`` (w, x, y, z)."""
    w, x, y, z = q
    n = w * w + x * x + y * y + z * z
    return np.array(
        [
            [(w * w + x * x - y * y - z * z) / n, 2 * (x * y - w * z) / n, 2 * (x * z + w * y) / n],
            [2 * (x * y + w * z) / n, (w * w - x * x + y * y - z * z) / n, 2 * (y * z - w * x) / n],
            [2 * (x * z - w * y) / n, 2 * (y * z + w * x) / n, (w * w - x * x - y * y + z * z) / n],
        ]
    )


def camera_path(count: int = 30, rate: float = 5.0) -> Trajectory:
    """``count`` camera-to-world poses along 77 degrees of an ellipse round the room centre.

    With s = tan(theta / 2) running linearly from -0.35 to 0.35 the position is rational in s;
    the camera looks ahead and in towards the centre (yaw tangent tan(theta / 2 + 1.06)), a
    little down, with a slow roll: 2.15 m of path. Camera x is right, y down, z forward.
    """
    poses = []
    for i in range(count):
        u = i / (count - 1)
        s = -0.35 + 0.7 * u
        c2, s2 = (1.0 - s * s) / (1.0 + s * s), 2.0 * s / (1.0 + s * s)  # cos, sin of theta
        position = [2.1 * c2 - 0.2, 1.5 * s2, 1.3 + 0.25 * u * (1.0 - u)]
        k = 1.8  # tan(1.06): heading (theta + 90 degrees) turned 31 degrees inwards
        yaw = (1.0, 0.0, 0.0, (s + k) / (1.0 - s * k))
        pitch = (1.0, 0.0, 0.07 + 0.08 * u * (1.0 - u), 0.0)  # body y is left: + looks down
        roll = (1.0, 0.02 * (u - 0.5), 0.0, 0.0)
        pose = np.eye(4)
        body = _rotation(_quat_mul(_quat_mul(yaw, pitch), roll))  # body x forward, z up
        pose[:3, 0], pose[:3, 1], pose[:3, 2] = -body[:, 1], -body[:, 2], body[:, 0]
        pose[:3, 3] = position
        poses.append(pose)
    return Trajectory(np.arange(count) / rate, np.asarray(poses))


def _hash(i: np.ndarray, j: np.ndarray, k: np.ndarray) -> np.ndarray:
    """A value in [0, 1) per integer triple (splitmix64 of a mixed key)."""
    h = i.astype(np.int64).astype(np.uint64) * np.uint64(0x9E3779B97F4A7C15)
    h ^= j.astype(np.int64).astype(np.uint64) * np.uint64(0xC2B2AE3D27D4EB4F)
    h ^= k.astype(np.int64).astype(np.uint64) * np.uint64(0x165667B19E3779F9)
    h ^= h >> np.uint64(30)
    h *= np.uint64(0xBF58476D1CE4E5B9)
    h ^= h >> np.uint64(27)
    h *= np.uint64(0x94D049BB133111EB)
    h ^= h >> np.uint64(31)
    return (h >> np.uint64(11)).astype(np.float64) * (1.0 / 9007199254740992.0)


def _noise(a: np.ndarray, b: np.ndarray, cell: float, key: np.ndarray) -> np.ndarray:
    """Value noise in [0, 1): hashed lattice values, smoothstep-interpolated, ``cell`` metres."""
    x, y = a / cell, b / cell
    i, j = np.floor(x), np.floor(y)
    fx, fy = x - i, y - j
    fx = fx * fx * (3.0 - 2.0 * fx)
    fy = fy * fy * (3.0 - 2.0 * fy)
    v00, v10 = _hash(i, j, key), _hash(i + 1.0, j, key)
    v01, v11 = _hash(i, j + 1.0, key), _hash(i + 1.0, j + 1.0, key)
    top = v00 + fx * (v10 - v00)
    bottom = v01 + fx * (v11 - v01)
    return top + fy * (bottom - top)


def _fade(cell: float, footprint: np.ndarray) -> np.ndarray:
    """0 where a feature of ``cell`` metres spans under 1.5 pixels, 1 above 3."""
    return np.clip((cell / footprint - 1.5) / 1.5, 0.0, 1.0)


def _texture(a: np.ndarray, b: np.ndarray, surface: np.ndarray, footprint: np.ndarray):
    """Brightness in about [0.1, 1.2] at planar coordinates (a, b) (metres) of ``surface``."""
    size = 0.18 + 0.04 * (surface % 3)  # tile edge (m)
    ti, tj = np.floor(a / size), np.floor(b / size)
    tile = 0.3 + 0.55 * _hash(ti, tj, surface)
    fade = _fade_tiles(size, footprint)
    value = 0.575 + (tile - 0.575) * fade
    for n, (cell, weight) in enumerate(((0.07, 0.5), (0.025, 0.3))):
        detail = _noise(a + 0.37 * n, b - 0.61 * n, cell, surface * 7 + n + 1) - 0.5
        value = value * (1.0 + weight * _fade(cell, footprint) * detail)
    return value


def _fade_tiles(size: np.ndarray, footprint: np.ndarray) -> np.ndarray:
    return np.clip((size / footprint - 2.0) / 2.0, 0.0, 1.0)


def _cast(origin: np.ndarray, d: list[np.ndarray]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Ray parameter, surface id and face axis of the nearest hit of each ray in the room."""
    n = len(d[0])
    inv = [np.divide(1.0, d[k], out=np.full(n, np.inf), where=d[k] != 0.0) for k in range(3)]
    lo, hi = ROOM
    best = np.full(n, np.inf)
    surface = np.zeros(n, dtype=np.int64)
    axis = np.zeros(n, dtype=np.int64)
    with np.errstate(invalid="ignore"):
        for k in range(3):  # leaving the room through the wall across axis k
            t = np.where(d[k] > 0.0, (hi[k] - origin[k]) * inv[k], (lo[k] - origin[k]) * inv[k])
            t = np.where(d[k] != 0.0, t, np.inf)
            closer = t < best
            best = np.where(closer, t, best)
            surface = np.where(closer, 2 * k + (d[k] > 0.0), surface)
            axis = np.where(closer, k, axis)
        for m, (blo, bhi) in enumerate(BOXES):
            near = np.full(n, -np.inf)
            far = np.full(n, np.inf)
            enter = np.zeros(n, dtype=np.int64)
            for k in range(3):
                t1 = (blo[k] - origin[k]) * inv[k]
                t2 = (bhi[k] - origin[k]) * inv[k]
                tmin, tmax = np.minimum(t1, t2), np.maximum(t1, t2)
                parallel = d[k] == 0.0
                inside = (origin[k] > blo[k]) & (origin[k] < bhi[k])
                tmin = np.where(parallel, np.where(inside, -np.inf, np.inf), tmin)
                tmax = np.where(parallel, np.where(inside, np.inf, -np.inf), tmax)
                later = tmin > near
                near = np.where(later, tmin, near)
                enter = np.where(later, k, enter)
                far = np.minimum(far, tmax)
            hit = (near <= far) & (near > 1e-9) & (near < best)
            best = np.where(hit, near, best)
            surface = np.where(hit, 8 + 3 * m + enter, surface)
            axis = np.where(hit, enter, axis)
    return best, surface, axis


def render(pose: np.ndarray, k: Intrinsics) -> np.ndarray:
    """RGB uint8 (H, W, 3) of the camera-to-world ``pose``: 2 x 2 rays a pixel, averaged."""
    w, h = k.width, k.height
    r = np.asarray(pose, dtype=np.float64)[:3, :3]
    origin = np.asarray(pose, dtype=np.float64)[:3, 3]
    v, u = np.mgrid[0:h, 0:w].astype(np.float64)
    total = np.zeros((h * w, 3))
    for dv, du in ((-0.25, -0.25), (-0.25, 0.25), (0.25, -0.25), (0.25, 0.25)):
        x = ((u.ravel() + du) - k.cx) / k.fx
        y = ((v.ravel() + dv) - k.cy) / k.fy
        d = [x * r[i, 0] + y * r[i, 1] + r[i, 2] for i in range(3)]
        t, surface, axis = _cast(origin, d)
        p = [origin[i] + t * d[i] for i in range(3)]
        a = np.where(axis == 0, p[1], p[0])
        b = np.where(axis == 2, p[1], p[2])
        length = np.sqrt(d[0] * d[0] + d[1] * d[1] + d[2] * d[2])
        footprint = t * length / k.fx  # metres a pixel spans at the hit, facing the camera
        value = _texture(a, b, surface, footprint)
        shade = np.choose(axis, _SHADE)
        tint = _TINTS[surface % 8]
        for c in range(3):
            total[:, c] += np.clip(value * shade * tint[:, c], 0.0, 1.0)
    rgb = np.floor(total * (255.0 / 4.0) + 0.5)
    return rgb.reshape(h, w, 3).astype(np.uint8)


def frames(count: int = 30, rate: float = 5.0, width: int = 320, height: int = 240):
    """The frames of :func:`camera_path` (with their true poses) and that trajectory."""
    k = intrinsics(width, height)
    path = camera_path(count, rate)
    out = [
        Frame(i, float(t), render(pose, k), k, pose)
        for i, (t, pose) in enumerate(zip(path.timestamps, path.poses, strict=True))
    ]
    return out, path
