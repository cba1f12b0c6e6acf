"""Small calibration text files: one-line pinhole calibrations and 4x4 matrix files."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from mgslam.errors import MgslamError

Calibration = tuple[float, float, float, float, tuple[float, ...]]

CALIB_FORMAT = "fx fy cx cy [k1 k2 p1 p2 [k3]]"


def _read_text(path: Path, what: str) -> str:
    if not path.exists():
        raise MgslamError(f"no such {what}", path)
    if not path.is_file():
        raise MgslamError(f"{what} is not a file", path)
    try:
        return path.read_text()
    except (OSError, UnicodeDecodeError) as exc:
        raise MgslamError(f"cannot read {what}: {exc}", path) from None


def read_calib(path: str | Path) -> Calibration:
    """Read a calibration file holding one line ``fx fy cx cy [k1 k2 p1 p2 [k3]]``.

    Blank lines and lines starting with ``#`` are ignored; anything else is an error naming the
    file and line. Returns ``(fx, fy, cx, cy, distortion)`` with ``distortion`` empty, 4 or 5 long.
    """
    path = Path(path)
    text = _read_text(path, "calibration file")
    found: tuple[int, list[float]] | None = None
    for number, raw in enumerate(text.splitlines(), start=1):
        line = raw.strip()
        if not line or line.startswith("#"):
            continue
        if found is not None:
            raise MgslamError(
                f"more than one calibration line (expected {CALIB_FORMAT})", path, number
            )
        parts = line.replace(",", " ").split()
        if len(parts) not in (4, 8, 9):
            raise MgslamError(
                f"expected 4, 8 or 9 numbers ({CALIB_FORMAT}), found {len(parts)}", path, number
            )
        try:
            values = [float(p) for p in parts]
        except ValueError:
            raise MgslamError(
                f"not a number in {line!r} (expected {CALIB_FORMAT})", path, number
            ) from None
        if not np.all(np.isfinite(values)):
            raise MgslamError("non-finite calibration value", path, number)
        if values[0] <= 0 or values[1] <= 0:
            raise MgslamError("focal lengths fx and fy must be positive", path, number)
        found = (number, values)
    if found is None:
        raise MgslamError(f"no calibration line (expected {CALIB_FORMAT})", path)
    values = found[1]
    distortion = tuple(values[4:])
    if not any(abs(k) > 0 for k in distortion):
        distortion = ()
    return values[0], values[1], values[2], values[3], distortion


def read_matrix(path: str | Path, rows: int = 4, cols: int = 4, finite: bool = True) -> np.ndarray:
    """A ``rows`` x ``cols`` matrix written as whitespace-separated numbers (any line layout).

    With ``finite`` False, inf and nan are accepted (ScanNet marks invalid poses that way).
    """
    path = Path(path)
    text = _read_text(path, "matrix file")
    values: list[float] = []
    for number, raw in enumerate(text.splitlines(), start=1):
        line = raw.strip()
        if not line or line.startswith("#"):
            continue
        try:
            row = [float(p) for p in line.replace(",", " ").split()]
        except ValueError:
            raise MgslamError(f"not a number in {line[:60]!r}", path, number) from None
        if finite and not np.all(np.isfinite(row)):
            raise MgslamError("non-finite value", path, number)
        values.extend(row)
    if len(values) != rows * cols:
        raise MgslamError(f"expected a {rows}x{cols} matrix, found {len(values)} numbers", path)
    return np.asarray(values, dtype=np.float64).reshape(rows, cols)
