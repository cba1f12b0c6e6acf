"""Built-in synthetic sequences: camera paths through the synthetic room, written as TUM RGB-D.

A sequence folder holds ``rgb/<stamp>.png``, ``depth/<stamp>.png`` (uint16, metres * 5000, 0
where nothing was hit), ``rgb.txt``, ``depth.txt``, ``groundtruth.txt`` (camera-to-world, TUM
format), ``calibration.txt`` (``fx fy cx cy``) and ``synthetic.json`` (the parameters). The
cache of rendered sequences, the built-in one among them, is ``mgslam.data.synthetic_cache``.
"""

from __future__ import annotations

import math
import os
import shutil
import tempfile
from concurrent.futures import Future, ThreadPoolExecutor
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from scipy.ndimage import gaussian_filter1d
from scipy.spatial.transform import Rotation
from tqdm import tqdm

from mgslam.atomic import write_json
from mgslam.camera import Intrinsics
from mgslam.data.blur import blur_frame, check_exposure
from mgslam.data.synthetic_render import render_view
from mgslam.data.synthetic_room import build_scene
from mgslam.data.synthetic_scene import ROOM_MAX, ROOM_MIN, SyntheticScene
from mgslam.errors import MgslamError
from mgslam.geometry import look_at
from mgslam.trajectory import Trajectory, read_trajectory, write_tum

__all__ = [
    "DEPTH_SCALE",
    "SyntheticScene",
    "build_scene",
    "camera_path",
    "render_sequence",
    "render_view",
    "synthetic_intrinsics",
]

DEPTH_SCALE = 5000.0  # TUM: depth png value = metres * 5000
GENERATOR_VERSION = 2  # bump when renders change, so cached sequences are rendered again
WALL_MARGIN = 0.5  # metres a camera keeps from walls, floor and ceiling
FURNITURE_CLEARANCE = 0.35  # metres a camera keeps from any furniture's bounding box
DEFAULT_NAME = "loop-400-15hz-s0"
_LOOP_AXES = (2.4, 1.7)  # ellipse semi-axes (m): about 13 m around
SEQUENCE_FILES = ("rgb.txt", "depth.txt", "groundtruth.txt", "calibration.txt", "synthetic.json")


def synthetic_intrinsics(width: int = 640, height: int = 480) -> Intrinsics:
    """The synthetic camera: fx = fy = 525 at 640x480, scaled with the image, centred."""
    return Intrinsics(
        fx=525.0 * width / 640.0,
        fy=525.0 * height / 480.0,
        cx=(width - 1) / 2.0,
        cy=(height - 1) / 2.0,
        width=int(width),
        height=int(height),
    )


# ----------------------------------------------------------------------------- camera paths


def _pose(position: np.ndarray, yaw: float, pitch: float, roll: float) -> np.ndarray:
    """Camera-to-world pose at ``position`` looking along yaw/pitch (z up), rolled by ``roll``."""
    forward = np.array(
        [math.cos(pitch) * math.cos(yaw), math.cos(pitch) * math.sin(yaw), math.sin(pitch)]
    )
    pose = look_at(position, position + forward)
    c, s = math.cos(roll), math.sin(roll)
    pose[:3, :3] = pose[:3, :3] @ np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    return pose


def _loop_poses(frames: int, seed: int) -> np.ndarray:
    """One lap of an ellipse around the room centre; frame ``frames`` would equal frame 0."""
    rng = np.random.default_rng([seed, 1])
    ph = rng.uniform(0.0, 2.0 * np.pi, 6)
    a, b = _LOOP_AXES
    poses = []
    for theta in 2.0 * np.pi * np.arange(frames) / frames:
        radial = 1.0 + 0.03 * math.sin(3.0 * theta + ph[0])
        pos = np.array(
            [
                a * radial * math.cos(theta),
                b * radial * math.sin(theta),
                1.35 + 0.12 * math.sin(2.0 * theta + ph[1]) + 0.05 * math.sin(5.0 * theta + ph[2]),
            ]
        )
        heading = math.atan2(b * math.cos(theta), -a * math.sin(theta))
        yaw = heading + 0.55 + 0.08 * math.sin(3.0 * theta + ph[3])  # turned in towards the centre
        pitch = -0.12 + 0.05 * math.sin(2.0 * theta + ph[4])
        roll = 0.03 * math.sin(4.0 * theta + ph[5])
        poses.append(_pose(pos, yaw, pitch, roll))
    return np.asarray(poses)


def _line_poses(frames: int, seed: int) -> np.ndarray:
    """Along the south wall, round a corner and up the east wall, looking at the walls."""
    rng = np.random.default_rng([seed, 2])
    ph = rng.uniform(0.0, 2.0 * np.pi, 3)
    y0, x1, radius = -1.55, 2.6, 0.8
    seg1 = np.linspace([-2.9, y0], [x1 - radius, y0], 600)
    angles = np.linspace(-np.pi / 2, 0.0, 160)
    arc = np.stack(
        [x1 - radius + radius * np.cos(angles), y0 + radius + radius * np.sin(angles)], 1
    )
    seg2 = np.linspace([x1, y0 + radius], [x1, 1.85], 360)
    dense = np.concatenate([seg1, arc[1:], seg2[1:]])
    arclen = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(dense, axis=0), axis=1))])
    step = np.gradient(dense, axis=0)
    heading = np.unwrap(np.arctan2(step[:, 1], step[:, 0]))
    heading = gaussian_filter1d(heading, sigma=40.0, mode="nearest")
    s = np.linspace(0.0, arclen[-1], frames)
    x, y = np.interp(s, arclen, dense[:, 0]), np.interp(s, arclen, dense[:, 1])
    yaw = np.interp(s, arclen, heading) - np.pi / 2 + 0.55  # look right of travel and ahead
    u = s / arclen[-1]
    poses = []
    for i in range(frames):
        z = 1.35 + 0.1 * math.sin(3.0 * np.pi * u[i] + ph[0])
        pitch = -0.1 + 0.04 * math.sin(4.0 * np.pi * u[i] + ph[1])
        roll = 0.02 * math.sin(5.0 * np.pi * u[i] + ph[2])
        poses.append(_pose(np.array([x[i], y[i], z]), float(yaw[i]), pitch, roll))
    return np.asarray(poses)


def _resample(source: Trajectory, frames: int, rate: float, where: Path) -> Trajectory:
    """``source`` at ``rate`` Hz from its first timestamp: linear positions, slerped rotations."""
    keep = np.concatenate([[True], np.diff(source.timestamps) > 1e-6])  # drop repeated stamps
    source = source.subset(np.nonzero(keep)[0])
    if len(source) < 2:
        raise MgslamError("a trajectory to follow needs at least two poses", where)
    t = source.timestamps
    count = min(frames, int(math.floor((t[-1] - t[0]) * rate + 1e-9)) + 1)
    if count < 2:
        raise MgslamError(
            f"spans {t[-1] - t[0]:.3f} s: too short for two frames at {rate:g} Hz", where
        )
    times = t[0] + np.arange(count) / rate
    times[-1] = min(times[-1], t[-1])
    return Trajectory(times - times[0], source.interpolated(times).poses)


def _level_rotation(poses: np.ndarray) -> np.ndarray:
    """A rotation making the file's world z-up and its main horizontal motion run along x.

    The file's own z is taken as up where its cameras' mean image-down vector points down
    (within 60 degrees); otherwise, where the cameras are held consistently upright, that
    mean down vector becomes -z (KITTI's y-down world); otherwise the file's frame is kept.
    """
    down = poses[:, :3, 1].mean(axis=0)
    strength = float(np.linalg.norm(down))
    g = np.eye(3)
    if strength > 0.5 and -down[2] / strength < 0.5:
        g = Rotation.align_vectors([[0.0, 0.0, -1.0]], [down / strength])[0].as_matrix()
    xy = (poses[:, :3, 3] @ g.T)[:, :2]
    xy = xy - xy.mean(axis=0)
    if len(xy) > 1 and np.abs(xy).max() > 1e-9:
        values, vectors = np.linalg.eigh(xy.T @ xy)
        main = vectors[:, int(np.argmax(values))]
        angle = -math.atan2(main[1], main[0])
        c, s = math.cos(angle), math.sin(angle)
        g = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]]) @ g
    return g


def _place(traj: Trajectory, scene: SyntheticScene, where: Path) -> tuple[Trajectory, dict]:
    """Rotate level, scale down only if needed, and move ``traj`` clear of walls and furniture."""
    g = _level_rotation(traj.poses)
    pos = traj.positions @ g.T
    lo_room, hi_room = ROOM_MIN + (WALL_MARGIN + 1e-6), ROOM_MAX - (WALL_MARGIN + 1e-6)
    extent = pos.max(axis=0) - pos.min(axis=0)
    ratio = (hi_room - lo_room) / np.maximum(extent, 1e-9)
    scale = float(min(1.0, ratio.min()))
    sample = pos[np.linspace(0, len(pos) - 1, min(len(pos), 400)).astype(int)]
    centre = 0.5 * (ROOM_MIN + ROOM_MAX)
    for _ in range(40):
        q = sample * scale
        qlo, qhi = pos.min(axis=0) * scale, pos.max(axis=0) * scale
        t_lo, t_hi = lo_room - qlo, hi_room - qhi
        want = centre - 0.5 * (qlo + qhi)
        want[2] = 1.4 - float(q[:, 2].mean())
        want = np.clip(want, t_lo, np.maximum(t_lo, t_hi))
        gx = np.linspace(t_lo[0], max(t_lo[0], t_hi[0]), 33)
        gy = np.linspace(t_lo[1], max(t_lo[1], t_hi[1]), 25)
        cand = np.stack(np.meshgrid(gx, gy, indexing="ij"), axis=-1).reshape(-1, 2)
        cand = np.concatenate([cand, np.full((len(cand), 1), want[2])], axis=1)
        cand = np.concatenate([want[None], cand])
        cand = cand[np.argsort(np.linalg.norm(cand - want, axis=1), kind="stable")]
        for chunk in np.array_split(cand, max(1, len(cand) // 64)):
            clear = np.array([scene.clearance(q + c).min() for c in chunk])
            good = np.nonzero(clear >= FURNITURE_CLEARANCE)[0]
            if len(good):
                offset = chunk[good[0]]
                final = pos * scale + offset
                if scene.clearance(final).min() >= FURNITURE_CLEARANCE:
                    return _apply(traj, g, scale, offset), {
                        "scale": scale,
                        "rotation": g.tolist(),
                        "translation": offset.tolist(),
                    }
        scale *= 0.85
    raise MgslamError("cannot place this trajectory in the room clear of the furniture", where)


def _apply(traj: Trajectory, g: np.ndarray, scale: float, offset: np.ndarray) -> Trajectory:
    """Rotate by ``g``, scale positions and shift them by ``offset``."""
    poses = traj.poses.copy()
    poses[:, :3, :3] = np.einsum("ij,njk->nik", g, poses[:, :3, :3])
    poses[:, :3, 3] = traj.positions @ g.T * scale + offset
    return Trajectory(traj.timestamps, poses)


def _path_kind(path: str | Path) -> str:
    """ "loop", "line" or "file"; MgslamError for anything else."""
    text = str(path)
    if text in ("loop", "line"):
        return text
    if not Path(text).is_file():
        raise MgslamError(
            "not 'loop', 'line' or a trajectory file"
            + ("" if not Path(text).exists() else " (a folder)"),
            text,
        )
    return "file"


def camera_path(
    kind: str | Path = "loop", frames: int = 400, rate: float = 15.0, seed: int = 0
) -> Trajectory:
    """The camera-to-world trajectory of a synthetic sequence, timestamps from 0 at ``rate`` Hz.

    ``kind``: "loop" (a lap of an ellipse about 13 m around, back to the start), "line" (a
    traverse that never returns) or a TUM/EuRoC/KITTI trajectory file, resampled at ``rate``
    over its time span (at most ``frames`` poses) and placed in the room of ``seed``.
    """
    return _camera_path(kind, frames, rate, seed)[0]


def _camera_path(
    kind: str | Path, frames: int, rate: float, seed: int, scene: SyntheticScene | None = None
) -> tuple[Trajectory, dict[str, Any]]:
    """The trajectory and, for a file path, how it was placed in the room."""
    _check_numbers(frames, rate, seed)
    which = _path_kind(kind)
    stamps = np.arange(frames) / rate
    if which == "loop":
        return Trajectory(stamps, _loop_poses(frames, seed)), {}
    if which == "line":
        return Trajectory(stamps, _line_poses(frames, seed)), {}
    where = Path(kind)
    source = _resample(read_trajectory(where), frames, rate, where)
    return _place(source, scene if scene is not None else build_scene(seed), where)


def _check_numbers(frames: int, rate: float, seed: int) -> None:
    """MgslamError unless frames, rate and seed are usable."""
    if isinstance(frames, bool) or not isinstance(frames, int | np.integer) or frames < 2:
        raise MgslamError(f"frames must be an integer of at least 2, not {frames!r}")
    if not (isinstance(rate, int | float) and math.isfinite(rate) and 0.0 < rate <= 1000.0):
        raise MgslamError(f"rate must be a number of Hz in (0, 1000], not {rate!r}")
    if isinstance(seed, bool) or not isinstance(seed, int | np.integer) or seed < 0:
        raise MgslamError(f"seed must be a non-negative integer, not {seed!r}")


# ----------------------------------------------------------------------------- writing


def _check_target(out: Path, overwrite: bool) -> None:
    """MgslamError where ``out`` may not be (over)written."""
    if out.exists() and not out.is_dir():
        raise MgslamError("exists and is not a folder", out)
    if out.is_dir() and any(out.iterdir()):
        if not overwrite:
            raise MgslamError("folder exists and is not empty (overwrite it with --overwrite)", out)
        if not (out / "synthetic.json").is_file():
            raise MgslamError("not a synthetic sequence folder: refusing to overwrite it", out)


def _write_png(path: Path, image: np.ndarray) -> None:
    """Write an image; MgslamError where that fails."""
    if not cv2.imwrite(str(path), image, [cv2.IMWRITE_PNG_COMPRESSION, 3]):
        raise MgslamError("cannot write image", path)


def render_sequence(
    out: str | Path,
    path: str | Path = "loop",
    frames: int = 400,
    rate: float = 15.0,
    seed: int = 0,
    width: int = 640,
    height: int = 480,
    progress: bool = True,
    overwrite: bool = False,
    exposure: float = 0.0,
) -> Path:
    """Render a synthetic TUM RGB-D sequence into the folder ``out`` and return it.

    ``exposure`` > 0 motion-blurs the colour frames (``mgslam.data.blur``), not the depths.
    The folder appears complete or not at all (rendered into a folder of this process's own
    beside it, ``.<name>.*.tmp``, then renamed). An existing non-empty ``out`` is refused unless
    ``overwrite`` is set and it holds a previous synthetic sequence (a ``synthetic.json``).
    """
    out = Path(out).expanduser()
    target = out.resolve()
    if not target.name:
        raise MgslamError("not a folder that can be created", out)
    _check_numbers(frames, rate, seed)
    for name, v in (("width", width), ("height", height)):
        if isinstance(v, bool) or not isinstance(v, int | np.integer) or not 16 <= v <= 4096:
            raise MgslamError(f"{name} must be an integer from 16 to 4096, not {v!r}")
    check_exposure(exposure)
    kind = _path_kind(path)
    _check_target(target, overwrite)
    scene = build_scene(int(seed))
    traj, placement = _camera_path(path, frames, rate, seed, scene)
    clearance = float(scene.clearance(traj.positions).min())
    if clearance < 0.3:  # guards the built-in paths against layout changes
        raise RuntimeError(f"camera path comes {clearance:.2f} m close to furniture")
    intrinsics = synthetic_intrinsics(int(width), int(height))
    info: dict[str, Any] = {
        "generator": "mgslam synthetic",
        "version": GENERATOR_VERSION,
        "path": kind if kind != "file" else str(Path(path).resolve()),
        "path_kind": kind,
        "frames": len(traj),
        "frames_requested": int(frames),
        "rate": float(rate),
        "seed": int(seed),
        "width": int(width),
        "height": int(height),
        "path_length_m": round(traj.path_length(), 4),
        "intrinsics": {
            "fx": intrinsics.fx,
            "fy": intrinsics.fy,
            "cx": intrinsics.cx,
            "cy": intrinsics.cy,
        },
        "depth_scale": DEPTH_SCALE,
        "room_m": [ROOM_MIN.tolist(), ROOM_MAX.tolist()],
        "min_furniture_clearance_m": round(clearance, 4),
    }
    info.update({"exposure": float(exposure)} if exposure > 0 else {})
    if placement:
        info["placement"] = placement
    tmp = _private_folder(target, out)
    try:
        stamps = [f"{t:.6f}" for t in traj.timestamps]
        _render_frames(scene, traj, intrinsics, stamps, tmp, progress, target.name, exposure)
        _write_text_files(tmp, stamps, traj, intrinsics, info)
        if target.is_dir():
            shutil.rmtree(target)
        os.replace(tmp, target)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return out


def _private_folder(target: Path, out: Path) -> Path:
    """A new folder beside ``target`` (``.<name>.*.tmp``, with rgb/ and depth/) of this process's
    own: another process rendering the same sequence at once keeps its own."""
    try:
        target.parent.mkdir(parents=True, exist_ok=True)
        tmp = Path(tempfile.mkdtemp(prefix=f".{target.name}.", suffix=".tmp", dir=target.parent))
        umask = os.umask(0)
        os.umask(umask)
        os.chmod(tmp, 0o777 & ~umask)  # mkdtemp makes 0700; a dataset gets the usual modes
        (tmp / "rgb").mkdir()
        (tmp / "depth").mkdir()
    except OSError as exc:
        raise MgslamError(f"cannot create the output folder: {exc.strerror or exc}", out) from None
    return tmp


def _render_frames(
    scene: SyntheticScene,
    traj: Trajectory,
    intrinsics: Intrinsics,
    stamps: list[str],
    folder: Path,
    progress: bool,
    label: str,
    exposure: float = 0.0,
) -> None:
    """Render (and blur, ``exposure``) every pose; PNGs are encoded beside the next render."""
    pending: list[Future[None]] = []
    bar = tqdm(total=len(traj), desc=f"rendering {label}", unit="frame", disable=not progress)
    with ThreadPoolExecutor(max_workers=2) as pool, bar:
        for i, (stamp, pose) in enumerate(zip(stamps, traj.poses, strict=True)):
            rgb, depth = render_view(scene, pose, intrinsics)
            rgb = blur_frame(rgb, depth, intrinsics, traj.poses, i, exposure)
            depth16 = np.clip(np.rint(depth * DEPTH_SCALE), 0, 65535).astype(np.uint16)
            pending.append(
                pool.submit(_write_png, folder / "rgb" / f"{stamp}.png", rgb[:, :, ::-1])
            )
            pending.append(pool.submit(_write_png, folder / "depth" / f"{stamp}.png", depth16))
            while len(pending) > 6:
                pending.pop(0).result()
            bar.update()
        for job in pending:
            job.result()


def _write_text_files(
    folder: Path, stamps: list[str], traj: Trajectory, k: Intrinsics, info: dict[str, Any]
) -> None:
    """rgb.txt, depth.txt, groundtruth.txt, calibration.txt and synthetic.json."""
    for name, what, sub in (
        ("rgb.txt", "color images", "rgb"),
        ("depth.txt", "depth maps", "depth"),
    ):
        with open(folder / name, "w") as handle:
            handle.write(f"# {what}\n# file: 'mgslam synthetic, path {info['path']}'\n")
            handle.write("# timestamp filename\n")
            for stamp in stamps:
                handle.write(f"{stamp} {sub}/{stamp}.png\n")
    with open(folder / "calibration.txt", "w") as handle:
        handle.write(f"{k.fx:.6f} {k.fy:.6f} {k.cx:.6f} {k.cy:.6f}\n")
    write_tum(folder / "groundtruth.txt", traj)
    write_json(folder / "synthetic.json", info)
    umask = os.umask(0)
    os.umask(umask)
    for name in SEQUENCE_FILES:  # atomic writes make private files; these are an ordinary dataset
        os.chmod(folder / name, 0o666 & ~umask)
