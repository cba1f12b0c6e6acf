"""Readers over lists of image files (the base of the dataset readers), image folders and videos.

``ImageListReader`` holds what every file-based dataset has: image paths, timestamps, the raw
camera and per-frame ground truth; the dataset readers only parse their layout into it.
"""

from __future__ import annotations

import os
import re
from collections.abc import Iterator, Sequence
from pathlib import Path

import cv2
import numpy as np

from mgslam.camera import Intrinsics, checked
from mgslam.data.base import ImagePreprocessor, SequenceReader, load_rgb
from mgslam.data.calib import CALIB_FORMAT, read_calib
from mgslam.data.frame import Frame
from mgslam.errors import MgslamError
from mgslam.trajectory import Trajectory, read_trajectory

IMAGE_EXTENSIONS = (".png", ".jpg", ".jpeg", ".bmp")
VIDEO_EXTENSIONS = (".mp4", ".avi", ".mov", ".mkv", ".webm", ".m4v", ".mpg", ".mpeg", ".wmv")
MAX_GT_DT = 0.02  # s: a frame gets the nearest ground-truth pose at most this far in time
DEFAULT_RATE = 30.0  # Hz, for sequences without timestamps


def natural_key(text: str) -> tuple[tuple[int, int | str], ...]:
    """Sort key ordering embedded numbers by value: frame2 < frame10."""
    parts = re.split(r"(\d+)", text)
    return tuple((0, int(p)) if p.isdigit() else (1, p.lower()) for p in parts if p)


def associate(
    stamps: np.ndarray, trajectory: Trajectory | None, max_dt: float = MAX_GT_DT
) -> list[np.ndarray | None]:
    """For each frame timestamp the pose of the nearest ground-truth stamp within ``max_dt``."""
    stamps = np.asarray(stamps, dtype=np.float64)
    if trajectory is None or len(trajectory) == 0:
        return [None] * len(stamps)
    order = np.argsort(trajectory.timestamps, kind="stable")
    gt_t = trajectory.timestamps[order]
    right = np.clip(np.searchsorted(gt_t, stamps), 0, len(gt_t) - 1)
    left = np.clip(right - 1, 0, len(gt_t) - 1)
    pick = np.where(np.abs(gt_t[left] - stamps) <= np.abs(gt_t[right] - stamps), left, right)
    result: list[np.ndarray | None] = []
    for stamp, k in zip(stamps, pick, strict=True):
        ok = abs(gt_t[k] - stamp) <= max_dt
        result.append(trajectory.poses[order[k]].copy() if ok else None)
    return result


def load_gt(gt: str | Path | None) -> Trajectory | None:
    """A ground-truth trajectory file in any format ``read_trajectory`` reads, or None."""
    return None if gt is None else read_trajectory(gt)


def image_size(path: Path) -> tuple[int, int]:
    """(width, height) of an image file, read from the file."""
    image = load_rgb(path)
    return image.shape[1], image.shape[0]


FIRST_READABLE = 30  # frames tried for the sequence's image size before it is refused


def first_image_size(paths: Sequence[Path]) -> tuple[int, int]:
    """(width, height) of the first of ``paths`` that reads whole (a damaged or missing first
    frame is skipped later, like any other); MgslamError naming the first when none of the first
    FIRST_READABLE does."""
    first: MgslamError | None = None
    for path in paths[:FIRST_READABLE]:
        try:
            return image_size(path)
        except MgslamError as exc:
            first = first or exc
    assert first is not None
    if len(paths) == 1:
        raise first
    raise MgslamError(
        f"none of the first {min(len(paths), FIRST_READABLE)} frames reads whole "
        f"(the first: {first})",
        paths[0],
    )


def calib_intrinsics(calib: str | Path, width: int, height: int) -> Intrinsics:
    """Raw intrinsics of a ``width`` x ``height`` camera from a one-line calibration file."""
    fx, fy, cx, cy, distortion = read_calib(calib)
    return checked(Intrinsics(fx, fy, cx, cy, int(width), int(height), distortion), calib)


def check_size(width: int, height: int) -> None:
    """The configured output size must be positive."""
    if int(width) <= 0 or int(height) <= 0:
        raise MgslamError(f"output size {width}x{height} must be positive")


def check_rate(rate: float) -> None:
    """A frame rate must be positive."""
    if rate <= 0:
        raise MgslamError(f"frame rate must be positive, got {rate}")


class DecodedReader(SequenceReader):
    """State shared by readers that decode frames: pre-processing, timestamps, ground truth."""

    def __init__(self, root: str | Path, width: int = 640, height: int = 480):
        check_size(width, height)
        super().__init__(root, width, height)
        self._stamps = np.zeros(0)
        self._gt_poses: list[np.ndarray | None] = []
        self._gt: Trajectory | None = None
        self._pre: ImagePreprocessor | None = None

    @property
    def raw_intrinsics(self) -> Intrinsics:
        """The camera of the files on disk (before undistortion and resizing)."""
        assert self._pre is not None
        return self._pre.raw

    @property
    def intrinsics(self) -> Intrinsics:
        assert self._pre is not None
        return self._pre.output

    @property
    def timestamps(self) -> np.ndarray:
        return self._stamps.copy()

    @property
    def gt_poses(self) -> list[np.ndarray | None]:
        """Per-frame ground-truth camera-to-world poses (None where there is none)."""
        return [None if p is None else p.copy() for p in self._gt_poses]

    def ground_truth(self) -> Trajectory | None:
        return self._gt

    def _frame(self, index: int, rgb: np.ndarray, source: Path) -> Frame:
        """Frame ``index`` from its decoded RGB image, pre-processed."""
        assert self._pre is not None
        gt = self._gt_poses[index]
        return Frame(
            index=index,
            timestamp=float(self._stamps[index]),
            image=self._pre(rgb, source),
            intrinsics=self.intrinsics,
            gt_pose=None if gt is None else gt.copy(),
            path=str(source),
        )


class ImageListReader(DecodedReader):
    """Frames from a list of image files; images are read only when iterated.

    Subclasses parse their layout and call ``_setup``.
    """

    def __init__(self, root: str | Path, width: int = 640, height: int = 480):
        super().__init__(root, width, height)
        self._paths: list[Path] = []

    def _setup(
        self,
        paths: Sequence[Path],
        stamps: np.ndarray,
        raw: Intrinsics,
        gt_poses: Sequence[np.ndarray | None] | None = None,
        ground_truth: Trajectory | None = None,
    ) -> None:
        if not paths:
            raise MgslamError("no frames in sequence", self.root)
        self._paths = list(paths)
        self._stamps = np.asarray(stamps, dtype=np.float64).reshape(-1)
        if len(self._stamps) != len(self._paths):
            raise ValueError("paths and timestamps differ in length")
        if gt_poses is None:
            gt_poses = associate(self._stamps, ground_truth)
        self._gt_poses = list(gt_poses)
        self._gt = ground_truth
        self._pre = ImagePreprocessor(raw, self.width, self.height)

    @property
    def paths(self) -> list[Path]:
        return list(self._paths)

    def __len__(self) -> int:
        return len(self._paths)

    def __iter__(self) -> Iterator[Frame]:
        """Frames in order; a missing, corrupt or truncated image, or one of another size, is
        skipped with a one-line warning on stderr (``skip``: its index and the reason)."""
        self.skipped = []
        self.skip_reasons = {}
        for index, path in enumerate(self._paths):
            try:
                frame = self._frame(index, load_rgb(path), path)
            except MgslamError as exc:
                self.skip(index, str(exc))
                continue
            yield frame


def _numeric_stems(paths: Sequence[Path]) -> np.ndarray | None:
    try:
        values = np.array([float(p.stem) for p in paths], dtype=np.float64)
    except ValueError:
        return None
    return values if np.all(np.isfinite(values)) else None


def image_files(folder: Path) -> list[Path]:
    """The image files in ``folder``, in frame order (``sort_frames``)."""
    return sort_frames(
        [p for p in folder.iterdir() if p.is_file() and p.suffix.lower() in IMAGE_EXTENSIONS]
    )


def sort_frames(paths: Sequence[Path]) -> list[Path]:
    """Image files in frame order: by value where every stem is a number, else natural order."""
    values = _numeric_stems(paths)
    if values is not None:
        return [paths[i] for i in np.argsort(values, kind="stable")]
    return sorted(paths, key=lambda p: natural_key(p.name))


def _stem_timestamps(paths: Sequence[Path], rate: float) -> np.ndarray:
    """Timestamps from numeric file stems, else index / rate.

    Stems that are all numbers are timestamps (values above 1e15 are nanoseconds), except a run
    of consecutive integers (0001, 0002, ...): those are frame counters, so index / rate is used.
    """
    index_stamps = np.arange(len(paths), dtype=np.float64) / rate
    values = _numeric_stems(paths)
    if values is None:
        return index_stamps
    integers = all(re.fullmatch(r"\d+", p.stem) for p in paths)
    if integers and (len(values) < 2 or np.all(np.diff(values) == 1)):
        return index_stamps
    return values * 1e-9 if np.all(values > 1e15) else values


def _need_calib(calib: str | Path | None, source: Path, what: str) -> str | Path:
    if calib is None:
        raise MgslamError(
            f"{what} has no camera calibration: pass --calib FILE (one line {CALIB_FORMAT})", source
        )
    return calib


class ImageFolderReader(ImageListReader):
    """A folder of png/jpg/jpeg/bmp images in frame order (``sort_frames``); needs a calibration.

    Timestamps are parsed from the names where every stem is a number (see ``_stem_timestamps``),
    else they are index / ``rate`` (default 30 Hz).
    """

    kind = "images"

    def __init__(
        self,
        root: str | Path,
        width: int = 640,
        height: int = 480,
        calib: str | Path | None = None,
        gt: str | Path | None = None,
        rate: float = DEFAULT_RATE,
    ):
        super().__init__(root, width, height)
        if not self.root.is_dir():
            raise MgslamError("no such folder", self.root)
        check_rate(rate)
        paths = image_files(self.root)
        if not paths:
            raise MgslamError(f"no frames: no {'/'.join(IMAGE_EXTENSIONS)} images", self.root)
        calib = _need_calib(calib, self.root, "a folder of images")
        stamps = _stem_timestamps(paths, rate)
        bad = np.nonzero(np.diff(stamps) <= 0)[0]
        if len(bad):
            raise MgslamError(
                "timestamps from file names are not strictly increasing", paths[bad[0] + 1]
            )
        raw = calib_intrinsics(calib, *first_image_size(paths))
        self._setup(paths, stamps, raw, ground_truth=load_gt(gt))


def open_capture(path: Path) -> cv2.VideoCapture:
    """``cv2.VideoCapture`` of ``path`` without FFmpeg's and OpenCV's own log lines on stderr
    (a broken file is reported once, by the caller)."""
    os.environ.setdefault("OPENCV_FFMPEG_LOGLEVEL", "-8")  # read when FFmpeg is first used
    level = cv2.utils.logging.getLogLevel()
    cv2.utils.logging.setLogLevel(cv2.utils.logging.LOG_LEVEL_SILENT)
    try:
        return cv2.VideoCapture(str(path))
    finally:
        cv2.utils.logging.setLogLevel(level)


class VideoReader(DecodedReader):
    """A video file read with OpenCV; timestamps are frame index / fps (30 Hz if unknown)."""

    kind = "video"

    def __init__(
        self,
        path: str | Path,
        width: int = 640,
        height: int = 480,
        calib: str | Path | None = None,
        gt: str | Path | None = None,
        rate: float | None = None,
    ):
        super().__init__(path, width, height)
        if not self.root.is_file():
            raise MgslamError("no such video file", self.root)
        calib = _need_calib(calib, self.root, "a video")
        capture = open_capture(self.root)
        try:
            if not capture.isOpened():
                raise MgslamError("cannot open video", self.root)
            count = int(capture.get(cv2.CAP_PROP_FRAME_COUNT))
            fps = float(capture.get(cv2.CAP_PROP_FPS))
            ok, first = capture.read()
            if not ok or first is None:
                raise MgslamError("no frames: video has no readable frame", self.root)
            if count <= 0:
                count = 1
                while capture.grab():
                    count += 1
        finally:
            capture.release()
        if rate is not None and rate > 0:
            fps = float(rate)
        elif not np.isfinite(fps) or fps <= 0:
            fps = DEFAULT_RATE
        self.fps = fps
        self._count = count
        raw = calib_intrinsics(calib, first.shape[1], first.shape[0])
        self._pre = ImagePreprocessor(raw, self.width, self.height)
        self._stamps = np.arange(count, dtype=np.float64) / fps
        self._gt = load_gt(gt)
        self._gt_poses = associate(self._stamps, self._gt)

    @property
    def name(self) -> str:
        return self.root.stem or "video"

    def __len__(self) -> int:
        return self._count

    def __iter__(self) -> Iterator[Frame]:
        """Decoded frames; stops early where the container overstated its frame count."""
        capture = open_capture(self.root)
        if not capture.isOpened():
            raise MgslamError("cannot open video", self.root)
        try:
            for index in range(self._count):
                ok, bgr = capture.read()
                if not ok or bgr is None:
                    if index == 0:
                        raise MgslamError("cannot decode the first frame", self.root)
                    return
                code = cv2.COLOR_GRAY2RGB if bgr.ndim == 2 else cv2.COLOR_BGR2RGB
                yield self._frame(index, cv2.cvtColor(bgr, code), self.root)
        finally:
            capture.release()
