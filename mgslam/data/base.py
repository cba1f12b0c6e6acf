"""What every dataset reader provides, and the shared image pre-processing."""

from __future__ import annotations

import sys
from abc import ABC, abstractmethod
from collections.abc import Iterable, Iterator
from pathlib import Path

import cv2
import numpy as np

from mgslam.camera import Intrinsics
from mgslam.data.frame import Frame
from mgslam.errors import MgslamError
from mgslam.trajectory import Trajectory


def load_rgb(path: str | Path) -> np.ndarray:
    """An image file as RGB uint8 HxWx3 (grey images are replicated); MgslamError where it is
    missing, unreadable or not whole (a JPEG without its end marker, a PNG without IEND: the
    decoder would fill the missing rows with grey)."""
    path = Path(path)
    if not path.is_file():
        raise MgslamError("image does not exist", path)
    try:
        data = path.read_bytes()
    except OSError as exc:
        raise MgslamError(f"cannot read image: {exc.strerror or exc}", path) from None
    problem = truncation(data)
    if problem:
        raise MgslamError(problem, path)
    try:
        image = cv2.imdecode(np.frombuffer(data, dtype=np.uint8), cv2.IMREAD_UNCHANGED)
    except cv2.error:  # an empty buffer, among others
        image = None
    if image is None or image.size == 0:
        raise MgslamError("unreadable or corrupt image", path)
    if image.dtype == np.uint16:
        image = (image >> 8).astype(np.uint8)
    if image.ndim == 2:
        return cv2.cvtColor(image, cv2.COLOR_GRAY2RGB)
    # OpenCV's conversions are ~20x faster than numpy's reversed-stride copy
    return cv2.cvtColor(image, cv2.COLOR_BGRA2RGB if image.shape[2] == 4 else cv2.COLOR_BGR2RGB)


def truncation(data: bytes) -> str | None:
    """Why an encoded JPEG or PNG is not whole (None where it looks whole or is another format).

    A JPEG must end with its end-of-image marker (FFD9; trailing padding allowed), a PNG with
    its IEND chunk: a file cut short decodes with its lower part grey.
    """
    if data[:2] == b"\xff\xd8":
        if data[-64:].rstrip(b"\x00\r\n\t ")[-2:] != b"\xff\xd9":
            return "truncated JPEG (no end-of-image marker): not decoded whole"
    elif data[:8] == b"\x89PNG\r\n\x1a\n" and b"IEND" not in data[-16:]:
        return "truncated PNG (no IEND chunk): not decoded whole"
    return None


class ImagePreprocessor:
    """Undistorts (where the camera has distortion) and resizes raw images to the output size."""

    def __init__(self, raw: Intrinsics, width: int, height: int):
        self.raw = raw
        self.output = raw.undistorted().resized(width, height)
        self._maps: tuple[np.ndarray, np.ndarray] | None = None
        if raw.is_distorted:
            self._maps = cv2.initUndistortRectifyMap(
                raw.K,
                np.asarray(raw.distortion, dtype=np.float64),
                None,
                self.output.K,
                (width, height),
                cv2.CV_32FC1,
            )

    def __call__(self, image: np.ndarray, source: str | Path | None = None) -> np.ndarray:
        h, w = image.shape[:2]
        if (w, h) != (self.raw.width, self.raw.height):
            raise MgslamError(
                f"image is {w}x{h}, expected {self.raw.width}x{self.raw.height} like the sequence",
                source,
            )
        if self._maps is not None:
            return cv2.remap(image, self._maps[0], self._maps[1], cv2.INTER_LINEAR)
        if (w, h) == (self.output.width, self.output.height):
            return image
        interp = cv2.INTER_AREA if w > self.output.width else cv2.INTER_LINEAR
        return cv2.resize(image, (self.output.width, self.output.height), interpolation=interp)


class SequenceReader(ABC):
    """A dataset sequence: frames yielded lazily, resized to ``width`` x ``height``."""

    kind: str = ""

    def __init__(self, root: str | Path, width: int = 640, height: int = 480):
        self.root = Path(root)
        self.width = int(width)
        self.height = int(height)
        self.skipped: list[int] = []  # indices of corrupt frames the last iteration skipped
        self.skip_reasons: dict[int, str] = {}  # why, by index

    def skip(self, index: int, reason: str) -> None:
        """Record frame ``index`` as skipped (with a one-line warning on stderr)."""
        self.skipped.append(index)
        self.skip_reasons[index] = reason
        print(f"warning: skipping frame {index}: {reason}", file=sys.stderr)

    @property
    def name(self) -> str:
        """A short name for run folders."""
        return self.root.resolve().name or "sequence"

    @property
    @abstractmethod
    def intrinsics(self) -> Intrinsics:
        """The intrinsics of the frames this reader yields (after undistortion and resizing)."""

    @abstractmethod
    def __len__(self) -> int:
        """Number of frames."""

    @abstractmethod
    def __iter__(self) -> Iterator[Frame]:
        """Frames in time order."""

    @property
    @abstractmethod
    def timestamps(self) -> np.ndarray:
        """Frame timestamps in seconds."""

    def frame_rate(self, stride: int = 1) -> float | None:
        """Frames per second of every ``stride``-th frame (the median step; None under 2 frames)."""
        steps = np.diff(self.timestamps[:: max(stride, 1)])
        steps = steps[steps > 0]
        return float(1.0 / np.median(steps)) if len(steps) else None

    def ground_truth(self) -> Trajectory | None:
        """Camera-to-world ground-truth poses where the dataset has them."""
        return None


def skipped_frames(reader: SequenceReader) -> list[dict[str, object]]:
    """The frames ``reader`` skipped, with the reason, for summary.json."""
    reasons = getattr(reader, "skip_reasons", {})
    return [{"frame": i, "reason": reasons.get(i, "")} for i in getattr(reader, "skipped", [])]


MIN_FRAMES_FOR_SHARE = 20  # frames read before the share of skipped ones can end a run


def check_skipped(reader: SequenceReader, tracked: int, max_share: float, final: bool) -> None:
    """MgslamError once more than ``max_share`` of the frames read so far were skipped (from
    MIN_FRAMES_FOR_SHARE frames on, or at the end of the sequence)."""
    skipped = list(getattr(reader, "skipped", []))
    seen = tracked + len(skipped)
    if not skipped or (seen < MIN_FRAMES_FOR_SHARE and not final):
        return
    if len(skipped) / seen > max_share:
        last = getattr(reader, "skip_reasons", {}).get(skipped[-1], "")
        raise MgslamError(
            f"{len(skipped)} of {seen} frames could not be read whole (more than "
            f"data.max_skipped = {max_share:g}); the last, frame {skipped[-1]}: {last}",
            reader.root,
        )


def select_frames(frames: Iterable[Frame], stride: int, max_frames: int) -> Iterator[Frame]:
    """Every ``stride``-th frame, at most ``max_frames`` of them (0: all)."""
    count = 0
    for position, frame in enumerate(frames):
        if position % max(stride, 1):
            continue
        if max_frames and count >= max_frames:
            return
        count += 1
        yield frame
