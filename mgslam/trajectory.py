"""Trajectories: timestamps and camera-to-world poses; TUM, EuRoC and KITTI file formats."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation, Slerp

from mgslam.atomic import atomic_open
from mgslam.errors import MgslamError
from mgslam.geometry import quat_to_rot, rot_to_quat


@dataclass
class Trajectory:
    """``timestamps`` (N,) in seconds and camera-to-world ``poses`` (N, 4, 4)."""

    timestamps: np.ndarray
    poses: np.ndarray

    def __post_init__(self) -> None:
        self.timestamps = np.asarray(self.timestamps, dtype=np.float64).reshape(-1)
        self.poses = np.asarray(self.poses, dtype=np.float64).reshape(-1, 4, 4)
        if len(self.timestamps) != len(self.poses):
            raise ValueError("timestamps and poses differ in length")

    def __len__(self) -> int:
        return len(self.timestamps)

    @property
    def positions(self) -> np.ndarray:
        return self.poses[:, :3, 3]

    def subset(self, index: np.ndarray) -> Trajectory:
        return Trajectory(self.timestamps[index], self.poses[index])

    def path_length(self) -> float:
        return float(np.linalg.norm(np.diff(self.positions, axis=0), axis=1).sum())

    def interpolated(self, times: np.ndarray) -> Trajectory:
        """The poses at ``times`` (within the span of these strictly increasing timestamps):
        positions linearly, rotations along the geodesic (slerp)."""
        times = np.asarray(times, dtype=np.float64).reshape(-1)
        t = self.timestamps
        poses = np.tile(np.eye(4), (len(times), 1, 1))
        poses[:, :3, :3] = Slerp(t, Rotation.from_matrix(self.poses[:, :3, :3]))(times).as_matrix()
        poses[:, :3, 3] = np.stack([np.interp(times, t, self.positions[:, k]) for k in range(3)], 1)
        return Trajectory(times, poses)

    def transformed(self, t: np.ndarray, scale: float = 1.0) -> Trajectory:
        """Apply the similarity ``x -> s R x + t`` (``t`` a 4x4 rigid transform) to every pose."""
        poses = self.poses.copy()
        poses[:, :3, 3] *= scale
        return Trajectory(self.timestamps, np.einsum("ij,njk->nik", t, poses))


def _read_lines(path: Path) -> list[str]:
    """Lines of a text file (a UTF-8 byte-order mark is skipped); MgslamError if unreadable."""
    if not path.is_file():
        raise MgslamError("no such file" if not path.exists() else "not a file", path)
    try:
        return path.read_text(encoding="utf-8-sig").splitlines()
    except (OSError, UnicodeDecodeError) as exc:
        raise MgslamError(f"cannot read: {exc}", path) from None


def _parse_rows(path: Path, columns: int, at_least: bool = False) -> tuple[np.ndarray, list[int]]:
    """Numeric rows of a text file, skipping blank lines and '#' comments.

    Rows hold exactly ``columns`` numbers (space or comma separated), or at least that many
    when ``at_least`` is set (only the first ``columns`` are kept).
    """
    rows: list[list[float]] = []
    lines: list[int] = []
    for number, raw in enumerate(_read_lines(path), start=1):
        line = raw.strip()
        if not line or line.startswith("#"):
            continue
        parts = line.replace(",", " ").split()
        if len(parts) < columns or (len(parts) != columns and not at_least):
            wanted = f"at least {columns}" if at_least else f"{columns}"
            raise MgslamError(f"expected {wanted} numbers, found {len(parts)}", path, number)
        try:
            values = [float(p) for p in parts[:columns]]
        except ValueError:
            raise MgslamError(f"not a number in {line[:80]!r}", path, number) from None
        if not np.all(np.isfinite(values)):
            raise MgslamError("non-finite value", path, number)
        rows.append(values)
        lines.append(number)
    if not rows:
        raise MgslamError("no poses in file", path)
    return np.asarray(rows), lines


def _check_quaternions(path: Path, quat: np.ndarray, lines: list[int]) -> None:
    norms = np.linalg.norm(quat, axis=1)
    if np.any(norms < 1e-6):
        raise MgslamError("zero quaternion", path, lines[int(np.argmin(norms))])


def _check_increasing(path: Path, stamps: np.ndarray, lines: list[int]) -> None:
    """Timestamps must not decrease; repeated stamps are kept (real TUM and EuRoC files have
    them, and evo accepts them)."""
    bad = np.nonzero(np.diff(stamps) < 0)[0]
    if len(bad):
        raise MgslamError(
            f"timestamp {stamps[bad[0] + 1]:.9f} is earlier than the one before it",
            path,
            lines[bad[0] + 1],
        )


def read_tum(path: str | Path) -> Trajectory:
    """Read ``timestamp tx ty tz qx qy qz qw`` lines."""
    path = Path(path)
    rows, lines = _parse_rows(path, 8)
    _check_increasing(path, rows[:, 0], lines)
    quat = rows[:, 4:8]
    _check_quaternions(path, quat, lines)
    poses = np.tile(np.eye(4), (len(rows), 1, 1))
    poses[:, :3, :3] = quat_to_rot(quat)
    poses[:, :3, 3] = rows[:, 1:4]
    return Trajectory(rows[:, 0], poses)


def write_tum(path: str | Path, trajectory: Trajectory) -> None:
    """Write a TUM trajectory file atomically."""
    quat = rot_to_quat(trajectory.poses[:, :3, :3]) if len(trajectory) else np.zeros((0, 4))
    with atomic_open(path) as handle:
        handle.write("# timestamp tx ty tz qx qy qz qw\n")
        for stamp, pose, q in zip(trajectory.timestamps, trajectory.poses, quat, strict=True):
            t = pose[:3, 3]
            handle.write(
                f"{stamp:.6f} {t[0]:.9f} {t[1]:.9f} {t[2]:.9f} "
                f"{q[0]:.9f} {q[1]:.9f} {q[2]:.9f} {q[3]:.9f}\n"
            )


def read_euroc_csv(path: str | Path, body_to_camera: np.ndarray | None = None) -> Trajectory:
    """Read EuRoC ``state_groundtruth_estimate0/data.csv`` (ns, p xyz, q wxyz, ...) body poses.

    ``body_to_camera`` is the sensor extrinsic T_BS; the result is then the camera's pose.
    """
    path = Path(path)
    data, lines = _parse_rows(path, 8, at_least=True)
    stamps = data[:, 0] * 1e-9
    _check_increasing(path, stamps, lines)
    _check_quaternions(path, data[:, 4:8], lines)
    poses = np.tile(np.eye(4), (len(data), 1, 1))
    poses[:, :3, :3] = quat_to_rot(data[:, [5, 6, 7, 4]])
    poses[:, :3, 3] = data[:, 1:4]
    if body_to_camera is not None:
        poses = poses @ body_to_camera
    return Trajectory(stamps, poses)


def write_euroc_csv(path: str | Path, trajectory: Trajectory) -> None:
    """Write poses in EuRoC's ground-truth csv layout (ns, p xyz, q wxyz)."""
    quat = rot_to_quat(trajectory.poses[:, :3, :3])
    with atomic_open(path) as handle:
        handle.write("#timestamp [ns],p_x [m],p_y [m],p_z [m],q_w [],q_x [],q_y [],q_z []\n")
        for stamp, pose, q in zip(trajectory.timestamps, trajectory.poses, quat, strict=True):
            t = pose[:3, 3]
            handle.write(
                f"{int(round(stamp * 1e9))},{t[0]:.9f},{t[1]:.9f},{t[2]:.9f},"
                f"{q[3]:.9f},{q[0]:.9f},{q[1]:.9f},{q[2]:.9f}\n"
            )


def read_kitti(path: str | Path, times: str | Path | None = None) -> Trajectory:
    """Read KITTI pose files (12 numbers a line, a 3x4 camera-to-world matrix).

    Timestamps come from ``times`` (one a line) where given, else the line index.
    """
    path = Path(path)
    rows, lines = _parse_rows(path, 12)
    poses = np.tile(np.eye(4), (len(rows), 1, 1))
    poses[:, :3, :4] = rows.reshape(-1, 3, 4)
    rot = poses[:, :3, :3]
    off = np.abs(np.einsum("nji,njk->nik", rot, rot) - np.eye(3)).max(axis=(1, 2))
    bad = np.nonzero((off > 1e-3) | (np.linalg.det(rot) <= 0))[0]
    if len(bad):
        raise MgslamError("the 3x3 part is not a rotation matrix", path, lines[bad[0]])
    if times is None:
        stamps = np.arange(len(rows), dtype=np.float64)
    else:
        stamp_rows, stamp_lines = _parse_rows(Path(times), 1)
        stamps = stamp_rows[:, 0]
        if len(stamps) != len(rows):
            raise MgslamError(f"{len(stamps)} timestamps for {len(rows)} poses", times)
        _check_increasing(Path(times), stamps, stamp_lines)
    return Trajectory(stamps, poses)


def write_kitti(path: str | Path, trajectory: Trajectory) -> None:
    """Write KITTI pose lines (3x4 row-major camera-to-world)."""
    with atomic_open(path) as handle:
        for pose in trajectory.poses:
            handle.write(" ".join(f"{v:.9e}" for v in pose[:3, :4].reshape(-1)) + "\n")


def read_euroc_cam_txt(path: str | Path) -> Trajectory:
    """Read DPVO's EuRoC ground truth: ns, camera centre xyz, world-to-camera quaternion wxyz."""
    path = Path(path)
    rows, lines = _parse_rows(path, 8)
    stamps = rows[:, 0] * 1e-9
    _check_increasing(path, stamps, lines)
    _check_quaternions(path, rows[:, 4:8], lines)
    poses = np.tile(np.eye(4), (len(rows), 1, 1))
    r_cw = quat_to_rot(rows[:, [5, 6, 7, 4]])
    poses[:, :3, :3] = np.swapaxes(r_cw, 1, 2)
    poses[:, :3, 3] = rows[:, 1:4]
    return Trajectory(stamps, poses)


def read_trajectory(path: str | Path) -> Trajectory:
    """Read a trajectory, detecting its format from the file's first data line.

    Comma-separated: EuRoC csv; 12 numbers: KITTI; 8 numbers with nanosecond stamps: DPVO's
    EuRoC camera ground truth; otherwise TUM.
    """
    path = Path(path)
    first = ""
    for raw in _read_lines(path):
        if raw.strip() and not raw.lstrip().startswith("#"):
            first = raw.strip()
            break
    if not first:
        raise MgslamError("no poses in file", path)
    if "," in first:
        return read_euroc_csv(path)
    count = len(first.split())
    if count == 12:
        return read_kitti(path)
    try:
        nanoseconds = float(first.split()[0]) > 1e15
    except ValueError:
        nanoseconds = False
    return read_euroc_cam_txt(path) if nanoseconds else read_tum(path)
