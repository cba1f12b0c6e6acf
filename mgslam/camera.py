"""Pinhole camera intrinsics with optional radial-tangential distortion."""

from __future__ import annotations

from dataclasses import dataclass, field, replace

import numpy as np

from mgslam.errors import MgslamError

REFERENCE_WIDTH = 640.0  # px: the image width pixel thresholds of the configs are given for


@dataclass(frozen=True)
class Intrinsics:
    """Pinhole intrinsics of an image of ``width`` x ``height`` pixels.

    ``distortion`` holds OpenCV's (k1, k2, p1, p2[, k3]) or is empty for an undistorted camera.
    """

    fx: float
    fy: float
    cx: float
    cy: float
    width: int
    height: int
    distortion: tuple[float, ...] = field(default=())

    @property
    def K(self) -> np.ndarray:  # noqa: N802 - the conventional name
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    @property
    def vector(self) -> np.ndarray:
        """(fx, fy, cx, cy) as a float array."""
        return np.array([self.fx, self.fy, self.cx, self.cy], dtype=np.float64)

    @property
    def pixel_scale(self) -> float:
        """This image's width over ``REFERENCE_WIDTH``: pixel thresholds given for 640 px wide
        images are multiplied by it, so that they mean the same angle at any resolution."""
        return self.width / REFERENCE_WIDTH

    @property
    def is_distorted(self) -> bool:
        return any(abs(k) > 0 for k in self.distortion)

    def resized(self, width: int, height: int) -> Intrinsics:
        """Intrinsics of the same camera with the image resized to ``width`` x ``height``.

        Pixel centres are kept consistent: u' = (u + 0.5) * s - 0.5.
        """
        sx = width / self.width
        sy = height / self.height
        return replace(
            self,
            fx=self.fx * sx,
            fy=self.fy * sy,
            cx=(self.cx + 0.5) * sx - 0.5,
            cy=(self.cy + 0.5) * sy - 0.5,
            width=int(width),
            height=int(height),
        )

    def undistorted(self) -> Intrinsics:
        """The same intrinsics without distortion (the target of undistortion)."""
        return replace(self, distortion=())


def checked(intrinsics: Intrinsics, source: object = None) -> Intrinsics:
    """``intrinsics`` where its principal point lies inside the image, else MgslamError naming
    ``source`` (the calibration file)."""
    k = intrinsics
    if not (0.0 < k.cx < k.width and 0.0 < k.cy < k.height):
        raise MgslamError(
            f"principal point ({k.cx:g}, {k.cy:g}) lies outside the {k.width}x{k.height} image",
            None if source is None else str(source),
        )
    return k
