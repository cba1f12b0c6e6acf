"""Which dataset layout a path holds, and opening it with the matching reader."""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path
from typing import Any

from mgslam.data.base import SequenceReader
from mgslam.data.euroc import EurocReader
from mgslam.data.folder import IMAGE_EXTENSIONS, VIDEO_EXTENSIONS, ImageFolderReader, VideoReader
from mgslam.data.kitti import KittiReader, kitti_image_folder
from mgslam.data.replica import ReplicaReader
from mgslam.data.scannet import ScannetReader
from mgslam.data.tum import TumReader
from mgslam.errors import MgslamError

DATASET_KINDS = ("tum", "euroc", "replica", "scannet", "kitti", "images", "video")

LAYOUTS = (
    "tum (rgb.txt)",
    "euroc (mav0/cam0/data.csv)",
    "replica (results/ and traj.txt)",
    "scannet (color/ and intrinsic/)",
    "kitti (image_0/, image_2/ or image_l/ and calib.txt)",
    "images (a folder of png/jpg/jpeg/bmp files)",
    f"video (a {'/'.join(e[1:] for e in VIDEO_EXTENSIONS)} file)",
)

_PRESETS = {
    "tum": "tum",
    "euroc": "euroc",
    "replica": "replica",
    "scannet": "scannet",
    "kitti": "kitti",
    "images": "default",
    "video": "default",
}


def _unknown_layout(path: Path, what: str) -> MgslamError:
    return MgslamError(f"{what}; known layouts: {'; '.join(LAYOUTS)}", path)


def detect_kind(path: str | Path) -> str:
    """The dataset kind (one of ``DATASET_KINDS``) of a folder or file, from its contents."""
    path = Path(path)
    if not path.exists():
        raise MgslamError("no such file or directory", path)
    if path.is_file():
        if path.suffix.lower() in VIDEO_EXTENSIONS:
            return "video"
        raise _unknown_layout(path, "not a video file or a dataset folder")
    if (path / "rgb.txt").is_file():
        return "tum"
    if (
        (path / "mav0").is_dir()
        or (path / "cam0" / "data.csv").is_file()
        or ((path / "data.csv").is_file() and (path / "sensor.yaml").is_file())
    ):
        return "euroc"
    if (path / "results").is_dir() and (path / "traj.txt").is_file():
        return "replica"
    if (path / "color").is_dir() and (path / "intrinsic").is_dir():
        return "scannet"
    if kitti_image_folder(path) is not None and (path / "calib.txt").is_file():
        return "kitti"
    try:
        entries = list(path.iterdir())
    except OSError as exc:
        raise MgslamError(f"cannot list folder: {exc}", path) from None
    if any(p.is_file() and p.suffix.lower() in IMAGE_EXTENSIONS for p in entries):
        return "images"
    if not entries:
        raise _unknown_layout(path, "empty folder")
    raise _unknown_layout(path, "unknown dataset layout")


def preset_for(kind: str) -> str:
    """The config preset (configs/<name>.yaml) that suits a dataset kind."""
    if kind not in _PRESETS:
        raise MgslamError(f"unknown dataset kind {kind!r} (known: {', '.join(DATASET_KINDS)})")
    return _PRESETS[kind]


def open_sequence(
    path: str | Path,
    kind: str | None = None,
    width: int = 640,
    height: int = 480,
    calib: str | Path | None = None,
    gt: str | Path | None = None,
    rate: float | None = None,
) -> SequenceReader:
    """A reader for ``path``; ``kind`` overrides detection.

    ``calib`` (a one-line calibration file) replaces the dataset's intrinsics and is required
    for image folders and videos; ``gt`` names a ground-truth trajectory file; ``rate`` (Hz) sets
    the frame rate of sequences without timestamps (images, replica, scannet, kitti without
    times.txt; video: its fps). KITTI frames keep their aspect ratio inside ``width`` x
    ``height`` (see ``KittiReader``).
    """
    path = Path(path)
    if kind is None:
        kind = detect_kind(path)
    elif kind not in DATASET_KINDS:
        raise MgslamError(f"unknown dataset kind {kind!r} (known: {', '.join(DATASET_KINDS)})")
    elif not path.exists():
        raise MgslamError("no such file or directory", path)
    if rate is not None and rate <= 0:
        raise MgslamError(f"frame rate must be positive, got {rate}")
    if kind == "tum":
        return TumReader(path, width, height, calib=calib, gt=gt)
    if kind == "euroc":
        return EurocReader(path, width, height, calib=calib, gt=gt)
    if kind == "video":
        return VideoReader(path, width, height, calib=calib, gt=gt, rate=rate)
    extra = {} if rate is None else {"rate": rate}
    if kind == "replica":
        return ReplicaReader(path, width, height, calib=calib, gt=gt, **extra)
    if kind == "scannet":
        return ScannetReader(path, width, height, calib=calib, gt=gt, **extra)
    if kind == "kitti":
        return KittiReader(path, width, height, calib=calib, gt=gt, **extra)
    return ImageFolderReader(path, width, height, calib=calib, gt=gt, **extra)


def reopen_input(source: Mapping[str, Any], with_gt: bool = False) -> SequenceReader:
    """The reader of a run's input as its ``summary.json`` ``input`` entry records it (path,
    dataset kind, size, calibration; the ground-truth file too with ``with_gt``). MgslamError
    where the record names no frames or they are gone."""
    if not source.get("path"):
        raise MgslamError("the run records no input path")
    path = Path(source["path"])
    if not path.exists():
        raise MgslamError("the run's input frames are gone", path)
    return open_sequence(
        path,
        kind=source.get("kind"),
        width=int(source["width"]),
        height=int(source["height"]),
        calib=source.get("calib"),
        gt=source.get("gt") if with_gt else None,
    )
