"""EuRoC MAV sequences (ASL layout): ``mav0/cam0/{data.csv, data/, sensor.yaml}``."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import yaml

from mgslam.camera import Intrinsics, checked
from mgslam.data.folder import ImageListReader, calib_intrinsics, load_gt
from mgslam.errors import MgslamError
from mgslam.trajectory import Trajectory, read_euroc_csv

RADTAN_NAMES = ("radial-tangential", "radtan", "plumb_bob")


class _TolerantLoader(yaml.SafeLoader):
    """A safe YAML loader that reads unknown tags (OpenCV's ``!!opencv-matrix``) as plain data."""


def _plain(loader: yaml.SafeLoader, suffix: str, node: yaml.Node) -> Any:
    if isinstance(node, yaml.MappingNode):
        return loader.construct_mapping(node, deep=True)
    if isinstance(node, yaml.SequenceNode):
        return loader.construct_sequence(node, deep=True)
    return loader.construct_scalar(node)


_TolerantLoader.add_multi_constructor("", _plain)


def read_sensor_yaml(path: Path) -> dict[str, Any]:
    """A EuRoC ``sensor.yaml`` as a dict; the ``%YAML:1.0`` line pyyaml rejects is dropped."""
    if not path.is_file():
        raise MgslamError("no such file (the camera's sensor.yaml)", path)
    try:
        text = path.read_text()
    except (OSError, UnicodeDecodeError) as exc:
        raise MgslamError(f"cannot read: {exc}", path) from None
    lines = ["" if line.lstrip().startswith("%YAML") else line for line in text.splitlines()]
    try:
        data = yaml.load("\n".join(lines), Loader=_TolerantLoader)  # noqa: S506 - safe subclass
    except yaml.YAMLError as exc:
        mark = getattr(exc, "problem_mark", None)
        line = None if mark is None else mark.line + 1
        raise MgslamError(f"does not parse: {getattr(exc, 'problem', exc)}", path, line) from None
    if not isinstance(data, dict):
        raise MgslamError("expected a mapping of sensor fields", path)
    return data


def _numbers(
    data: dict[str, Any], key: str, count: int | tuple[int, ...], path: Path
) -> list[float]:
    value = data.get(key)
    if isinstance(value, dict):
        value = value.get("data")
    counts = (count,) if isinstance(count, int) else count
    try:
        numbers = [float(v) for v in value]  # type: ignore[union-attr]
    except (TypeError, ValueError):
        raise MgslamError(f"field {key!r} missing or not a list of numbers", path) from None
    if len(numbers) not in counts or not np.all(np.isfinite(numbers)):
        expected = " or ".join(str(c) for c in counts)
        raise MgslamError(f"field {key!r} must hold {expected} finite numbers", path)
    return numbers


def parse_sensor(path: Path) -> tuple[Intrinsics, np.ndarray]:
    """Raw cam0 intrinsics and the body-to-camera extrinsic T_BS from ``sensor.yaml``."""
    data = read_sensor_yaml(path)
    width, height = _numbers(data, "resolution", 2, path)
    fx, fy, cx, cy = _numbers(data, "intrinsics", 4, path)
    model = str(data.get("distortion_model", "radial-tangential")).strip().lower()
    if model in ("none", ""):
        distortion: tuple[float, ...] = ()
    elif model in RADTAN_NAMES:
        distortion = tuple(_numbers(data, "distortion_coefficients", (4, 5), path))
    else:
        raise MgslamError(
            f"distortion model {model!r} is not supported (only radial-tangential)", path
        )
    t_bs = np.asarray(_numbers(data, "T_BS", 16, path)).reshape(4, 4)
    if width <= 0 or height <= 0 or fx <= 0 or fy <= 0:
        raise MgslamError("resolution and focal lengths must be positive", path)
    return checked(Intrinsics(fx, fy, cx, cy, int(width), int(height), distortion), path), t_bs


def find_cam0(root: Path) -> Path:
    """The ``cam0`` folder of a EuRoC sequence given its root, its ``mav0/`` or ``cam0/``."""
    for candidate in (root / "mav0" / "cam0", root / "cam0", root):
        if (candidate / "data.csv").is_file():
            return candidate
    raise MgslamError("not a EuRoC sequence: no mav0/cam0/data.csv", root)


def read_camera_csv(path: Path) -> tuple[list[Path], np.ndarray]:
    """Image paths and timestamps (s) from ``cam0/data.csv`` (``ns,filename`` lines)."""
    try:
        text = path.read_text()
    except (OSError, UnicodeDecodeError) as exc:
        raise MgslamError(f"cannot read: {exc}", path) from None
    paths: list[Path] = []
    nanos: list[int] = []
    for number, raw in enumerate(text.splitlines(), start=1):
        line = raw.strip()
        if not line or line.startswith("#"):
            continue
        parts = [p.strip() for p in line.split(",")]
        if len(parts) != 2:
            raise MgslamError(
                f"expected 'timestamp_ns,filename', found {line[:60]!r}", path, number
            )
        try:
            ns = int(parts[0])
        except ValueError:
            raise MgslamError(f"timestamp {parts[0]!r} is not an integer", path, number) from None
        if nanos and ns <= nanos[-1]:
            raise MgslamError("timestamps are not strictly increasing", path, number)
        image = path.parent / "data" / parts[1]  # a missing one is skipped when read
        nanos.append(ns)
        paths.append(image)
    if not paths:
        raise MgslamError("no frames listed", path)
    return paths, np.asarray(nanos, dtype=np.int64) * 1e-9


def _is_comma_separated(path: Path) -> bool:
    if not path.is_file():
        return False
    with open(path, errors="replace") as handle:
        for raw in handle:
            if raw.strip() and not raw.lstrip().startswith("#"):
                return "," in raw
    return False


class EurocReader(ImageListReader):
    """EuRoC cam0 frames, undistorted (radial-tangential) and resized.

    Ground truth: ``gt`` if given (any format ``read_trajectory`` reads; a comma-separated
    EuRoC csv holds body poses and is moved to cam0 with T_BS, DPVO's txt is cam0 already),
    else ``mav0/state_groundtruth_estimate0/data.csv`` (body poses, T_WB @ T_BS).
    """

    kind = "euroc"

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
        self.cam0 = find_cam0(self.root)
        paths, stamps = read_camera_csv(self.cam0 / "data.csv")
        raw, self.t_bs = parse_sensor(self.cam0 / "sensor.yaml")
        if calib is not None:
            raw = calib_intrinsics(calib, raw.width, raw.height)
        self._setup(paths, stamps, raw, ground_truth=self._truth(gt))

    def _truth(self, gt: str | Path | None) -> Trajectory | None:
        if gt is not None:
            if _is_comma_separated(Path(gt)):
                return read_euroc_csv(gt, body_to_camera=self.t_bs)
            return load_gt(gt)
        body = self.cam0.parent / "state_groundtruth_estimate0" / "data.csv"
        if body.is_file():
            return read_euroc_csv(body, body_to_camera=self.t_bs)
        return None

    @property
    def name(self) -> str:
        mav0 = self.cam0.resolve().parent
        return (mav0.parent if mav0.name == "mav0" else mav0).name or "euroc"
