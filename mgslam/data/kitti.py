"""KITTI odometry sequences: ``image_0/`` (or ``image_2/``, ``image_l/``), ``calib.txt``,
optional ``times.txt``, ground truth in ``poses.txt`` or ``../../poses/NN.txt``.

Frames keep their aspect ratio: they are scaled to fit inside the configured
``width`` x ``height`` (``fitted_size``), so 1241x376 becomes 1024x310 in the ``kitti`` preset's
1024x480 box instead of being stretched to 4:3.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from mgslam.camera import Intrinsics, checked
from mgslam.data.folder import (
    IMAGE_EXTENSIONS,
    ImageListReader,
    calib_intrinsics,
    check_rate,
    first_image_size,
    image_files,
    load_gt,
)
from mgslam.errors import MgslamError
from mgslam.trajectory import Trajectory, read_kitti

KITTI_RATE = 10.0  # Hz, where a sequence has no times.txt
# image folder -> the calib.txt row of its camera, in order of preference (image_0 and image_l
# are the left grey camera, whose poses the ground truth holds)
IMAGE_FOLDERS = (("image_0", "P0"), ("image_l", "P0"), ("image_2", "P2"))
CALIB_ROW = "P0: fx 0 cx tx 0 fy cy ty 0 0 1 tz (12 numbers, the label optional)"


def kitti_image_folder(root: Path) -> tuple[Path, str] | None:
    """The image folder of a KITTI sequence and the projection row (P0/P2) of its camera."""
    for name, row in IMAGE_FOLDERS:
        if (root / name).is_dir():
            return root / name, row
    return None


def fitted_size(width: int, height: int, box_width: int, box_height: int) -> tuple[int, int]:
    """The largest size of a ``width`` x ``height`` image's aspect ratio inside the box.

    The box's width with the height it implies (rounded) where that fits, else the box's height
    with its width; so a fitted size given as the box again comes back unchanged.
    """
    fit_height = max(1, round(height * box_width / width))
    if fit_height <= box_height:
        return int(box_width), fit_height
    return max(1, round(width * box_height / height)), int(box_height)


def _lines(path: Path, what: str) -> list[str]:
    if not path.is_file():
        raise MgslamError(f"no such {what}" if not path.exists() else f"{what} is not a file", path)
    try:
        return path.read_text(encoding="utf-8-sig").splitlines()
    except (OSError, UnicodeDecodeError) as exc:
        raise MgslamError(f"cannot read {what}: {exc}", path) from None


def read_projection(path: str | Path, row: str = "P0") -> np.ndarray:
    """The 3x4 projection matrix ``row`` (P0..P3) of a KITTI ``calib.txt``.

    Rows are 12 numbers, labelled (``P0: ...``, other labels such as ``Tr:`` are ignored) or
    bare, where the k-th bare row is P<k>. The 3x3 part must be a rectified pinhole matrix.
    """
    path = Path(path)
    wanted = int(row[1:])
    bare = 0
    found: tuple[int, list[str]] | None = None
    for number, raw in enumerate(_lines(path, "calibration file"), start=1):
        line = raw.strip()
        if not line or line.startswith("#"):
            continue
        parts = line.split()
        if parts[0].endswith(":"):
            if parts[0][:-1] == row:
                found = (number, parts[1:])
                break
            continue
        if len(parts) != 12:
            raise MgslamError(
                f"malformed calibration row: expected 12 numbers ({CALIB_ROW}), found {len(parts)}",
                path,
                number,
            )
        if bare == wanted:
            found = (number, parts)
            break
        bare += 1
    if found is None:
        raise MgslamError(f"no {row} row ({CALIB_ROW})", path)
    number, parts = found
    if len(parts) != 12:
        raise MgslamError(
            f"malformed {row} row: expected 12 numbers ({CALIB_ROW}), found {len(parts)}",
            path,
            number,
        )
    try:
        values = np.array([float(p) for p in parts], dtype=np.float64)
    except ValueError:
        raise MgslamError(
            f"malformed {row} row: not a number ({CALIB_ROW})", path, number
        ) from None
    if not np.all(np.isfinite(values)):
        raise MgslamError(f"non-finite value in the {row} row", path, number)
    p = values.reshape(3, 4)
    zeros = np.abs(p[[0, 1, 2, 2], [1, 0, 0, 1]]).max()
    if zeros > 1e-6 * max(1.0, abs(p[0, 0])) or abs(p[2, 2] - 1.0) > 1e-6:
        raise MgslamError(
            f"{row} row is not a rectified pinhole projection ({CALIB_ROW})", path, number
        )
    if p[0, 0] <= 0 or p[1, 1] <= 0:
        raise MgslamError(f"focal lengths in the {row} row must be positive", path, number)
    return p


def camera_offset(projection: np.ndarray) -> np.ndarray:
    """The 4x4 pose of a rectified camera in the camera-0 frame (KITTI's ground truth is
    camera 0's): the same rotation, centre ``-K^-1 p4``."""
    offset = np.eye(4)
    offset[:3, 3] = -np.linalg.solve(projection[:, :3], projection[:, 3])
    return offset


def read_times(path: Path, count: int) -> np.ndarray:
    """``count`` strictly increasing timestamps (s), one a line."""
    stamps: list[float] = []
    previous: float | None = None
    for number, raw in enumerate(_lines(path, "timestamp file"), start=1):
        line = raw.strip()
        if not line or line.startswith("#"):
            continue
        try:
            stamp = float(line)
        except ValueError:
            raise MgslamError(
                f"expected one timestamp, found {line[:60]!r}", path, number
            ) from None
        if not np.isfinite(stamp):
            raise MgslamError("non-finite timestamp", path, number)
        if previous is not None and stamp <= previous:
            raise MgslamError("timestamps are not strictly increasing", path, number)
        previous = stamp
        stamps.append(stamp)
    if len(stamps) != count:
        raise MgslamError(f"{len(stamps)} timestamps for {count} frames", path)
    return np.asarray(stamps, dtype=np.float64)


def _twelve_columns(path: Path) -> bool:
    """Whether a trajectory file's first data line has 12 numbers (KITTI pose rows)."""
    for raw in _lines(path, "ground-truth file"):
        line = raw.strip()
        if line and not line.startswith("#"):
            return "," not in line and len(line.split()) == 12
    return False


class KittiReader(ImageListReader):
    """A KITTI odometry sequence folder (``sequences/NN``) or a clip in the same layout.

    Frames are the images of ``image_0/`` (else ``image_l/``, else ``image_2/``) in numeric order;
    intrinsics the matching ``calib.txt`` row (P0, P0, P2) unless ``calib`` is given;
    timestamps ``times.txt`` where present, else index / ``rate`` (10 Hz). Ground truth is
    ``gt`` if given (KITTI rows matched by frame index, other formats by time), else
    ``poses.txt`` in the folder, else ``../../poses/NN.txt``: one camera-0-to-world 3x4 row per
    frame, moved to the camera of the P row (image_2 sits 6 cm left of image_0).

    Frames are scaled to fit inside ``width`` x ``height`` keeping their aspect ratio
    (``fitted_size``); ``width`` and ``height`` hold the size the frames come out at.
    """

    kind = "kitti"

    def __init__(
        self,
        root: str | Path,
        width: int = 640,
        height: int = 480,
        calib: str | Path | None = None,
        gt: str | Path | None = None,
        rate: float = KITTI_RATE,
    ):
        super().__init__(root, width, height)
        check_rate(rate)
        if not self.root.is_dir():
            raise MgslamError("no such folder", self.root)
        found = kitti_image_folder(self.root)
        if found is None:
            hint = ""
            if (self.root / "sequences").is_dir():
                hint = f"; pass one sequence, e.g. {self.root / 'sequences' / '00'}"
            names = ", ".join(f"{n}/" for n, _ in IMAGE_FOLDERS)
            raise MgslamError(f"not a KITTI odometry sequence: no {names} folder{hint}", self.root)
        images, row = found
        paths = image_files(images)
        if not paths:
            raise MgslamError(f"no frames: no {'/'.join(IMAGE_EXTENSIONS)} images", images)
        self.images = images
        raw_w, raw_h = first_image_size(paths)
        offset = np.eye(4)
        if calib is not None:
            raw = calib_intrinsics(calib, raw_w, raw_h)
        else:
            p = read_projection(self.root / "calib.txt", row)
            fx, fy, cx, cy = (float(v) for v in (p[0, 0], p[1, 1], p[0, 2], p[1, 2]))
            raw = checked(Intrinsics(fx, fy, cx, cy, raw_w, raw_h), self.root / "calib.txt")
            offset = camera_offset(p)
        self.width, self.height = fitted_size(raw_w, raw_h, self.width, self.height)
        times = self.root / "times.txt"
        if times.exists():
            stamps = read_times(times, len(paths))
        else:
            stamps = np.arange(len(paths), dtype=np.float64) / rate
        if gt is not None and not _twelve_columns(Path(gt)):
            self._setup(paths, stamps, raw, ground_truth=load_gt(gt))
            return
        source = Path(gt) if gt is not None else self._poses_file()
        if source is None:
            self._setup(paths, stamps, raw)
            return
        poses = read_kitti(source).poses
        if len(poses) != len(paths):
            raise MgslamError(f"{len(poses)} poses for {len(paths)} frames in {images}", source)
        poses = poses @ offset
        self._setup(paths, stamps, raw, list(poses), Trajectory(stamps, poses))

    def _poses_file(self) -> Path | None:
        beside = self.root / "poses.txt"
        if beside.exists():
            return beside
        resolved = self.root.resolve()
        if resolved.parent.name == "sequences":
            official = resolved.parent.parent / "poses" / f"{resolved.name}.txt"
            if official.exists():
                return official
        return None

    @property
    def name(self) -> str:
        resolved = self.root.resolve()
        if resolved.parent.name == "sequences":
            return f"kitti-{resolved.name}"
        return resolved.name or "kitti"
