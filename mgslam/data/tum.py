"""TUM RGB-D benchmark sequences: ``rgb.txt``, images and an optional ``groundtruth.txt``."""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np

from mgslam.camera import Intrinsics, checked
from mgslam.data.calib import CALIB_FORMAT, read_calib
from mgslam.data.folder import ImageListReader, calib_intrinsics, first_image_size, load_gt
from mgslam.errors import MgslamError
from mgslam.trajectory import read_tum

# The benchmark's published RGB calibrations: fx fy cx cy, distortion (k1 k2 p1 p2 k3).
TUM_CAMERAS: dict[int, tuple[float, float, float, float, tuple[float, ...]]] = {
    1: (517.3, 516.5, 318.6, 255.3, (0.2624, -0.9531, -0.0054, 0.0026, 1.1633)),
    2: (520.9, 521.0, 325.1, 249.7, (0.2312, -0.7849, -0.0033, -0.0001, 0.9172)),
    3: (535.4, 539.2, 320.1, 247.6, ()),
}


def freiburg_number(name: str) -> int | None:
    """1, 2 or 3 from a folder name such as ``rgbd_dataset_freiburg1_xyz`` (or ``fr2_desk``)."""
    match = re.search(r"freiburg([123])(?!\d)", name.lower())
    if match is None:
        match = re.search(r"(?:^|[^a-z])fr([123])(?!\d)", name.lower())
    return None if match is None else int(match.group(1))


def read_rgb_list(path: Path) -> tuple[list[Path], np.ndarray]:
    """Image paths and timestamps from an ``rgb.txt`` (``timestamp filename`` lines).

    Timestamps must increase (errors name the line); a named file that is missing is skipped
    when the frames are read, like any damaged frame.
    """
    if not path.is_file():
        raise MgslamError("no such file", path)
    try:
        text = path.read_text()
    except (OSError, UnicodeDecodeError) as exc:
        raise MgslamError(f"cannot read: {exc}", path) from None
    paths: list[Path] = []
    stamps: list[float] = []
    previous: float | None = None
    for number, raw in enumerate(text.splitlines(), start=1):
        line = raw.strip()
        if not line or line.startswith("#"):
            continue
        parts = line.split()
        if len(parts) != 2:
            raise MgslamError(f"expected 'timestamp filename', found {line[:60]!r}", path, number)
        try:
            stamp = float(parts[0])
        except ValueError:
            raise MgslamError(f"timestamp {parts[0]!r} is not a number", path, number) from None
        if not np.isfinite(stamp):
            raise MgslamError("non-finite timestamp", path, number)
        if previous is not None and stamp <= previous:
            raise MgslamError("timestamps are not strictly increasing", path, number)
        image = path.parent / parts[1]
        previous = stamp
        paths.append(image)
        stamps.append(stamp)
    if not paths:
        raise MgslamError("no frames listed", path)
    return paths, np.asarray(stamps)


class TumReader(ImageListReader):
    """A TUM RGB-D sequence folder (RGB only; depth is ignored).

    Intrinsics come from ``calib`` if given, else ``calibration.txt`` in the folder, else the
    published calibration of the freiburg1/2/3 camera named in the folder name. Ground truth is
    ``gt`` if given, else ``groundtruth.txt`` where present.
    """

    kind = "tum"

    def __init__(
        self,
        root: str | Path,
        width: int = 640,
        height: int = 480,
        calib: str | Path | None = None,
        gt: str | Path | None = None,
    ):
        super().__init__(root, width, height)
        if not self.root.is_dir():
            raise MgslamError("no such folder", self.root)
        paths, stamps = read_rgb_list(self.root / "rgb.txt")
        raw = self._camera(calib, *first_image_size(paths))
        if gt is not None:
            truth = load_gt(gt)
        elif (self.root / "groundtruth.txt").is_file():
            truth = read_tum(self.root / "groundtruth.txt")
        else:
            truth = None
        self._setup(paths, stamps, raw, ground_truth=truth)

    def _camera(self, calib: str | Path | None, width: int, height: int) -> Intrinsics:
        if calib is not None:
            return calib_intrinsics(calib, width, height)
        local = self.root / "calibration.txt"
        if local.is_file():
            fx, fy, cx, cy, distortion = read_calib(local)
            return checked(Intrinsics(fx, fy, cx, cy, width, height, distortion), local)
        number = freiburg_number(self.root.resolve().name)
        if number is None:
            raise MgslamError(
                "unknown TUM camera: the folder name names no freiburg1/2/3 and there is no "
                f"calibration.txt; pass --calib FILE (one line {CALIB_FORMAT})",
                self.root,
            )
        fx, fy, cx, cy, distortion = TUM_CAMERAS[number]
        published = Intrinsics(fx, fy, cx, cy, 640, 480, distortion)
        return published if (width, height) == (640, 480) else published.resized(width, height)
