"""Motion blur of a rendered view: the camera's own motion during the exposure, via its depth."""

from __future__ import annotations

import cv2
import numpy as np

from mgslam.camera import Intrinsics
from mgslam.errors import MgslamError


def check_exposure(exposure: float) -> None:
    """MgslamError unless ``exposure`` is a share of the frame interval, 0 to 1."""
    if isinstance(exposure, bool) or not (
        isinstance(exposure, int | float) and 0.0 <= exposure <= 1.0
    ):
        raise MgslamError(
            f"exposure must be a share of the frame interval from 0 to 1, not {exposure!r}"
        )


def frame_velocity(poses: np.ndarray, index: int) -> np.ndarray:
    """The camera motion over one frame interval at frame ``index`` (4, 4, in the camera's own
    coordinates): half the motion from the frame before to the frame after (one-sided at ends)."""
    before, after = max(index - 1, 0), min(index + 1, len(poses) - 1)
    if after == before:
        return np.eye(4)
    motion = np.linalg.inv(poses[before]) @ poses[after]
    steps = after - before
    velocity = np.eye(4)
    velocity[:3, :3] = cv2.Rodrigues(cv2.Rodrigues(motion[:3, :3])[0] / steps)[0]
    velocity[:3, 3] = motion[:3, 3] / steps
    return velocity


def exposure_blur(
    image: np.ndarray,
    depth: np.ndarray,
    k: Intrinsics,
    velocity: np.ndarray,
    exposure: float,
    step_px: float = 1.5,
) -> np.ndarray:
    """``image`` (H, W[, C], uint8) as seen while the camera moves by ``exposure`` x ``velocity``
    (4, 4: its motion over one frame interval, camera coordinates) centred on the rendered
    instant: the mean of the view warped through ``depth`` (z, metres) to instants at most about
    ``step_px`` apart. Occlusions are ignored (each pixel keeps its own depth)."""
    h, w = depth.shape
    if exposure <= 0.0:
        return image.copy()
    vv, uu = np.mgrid[0:h, 0:w].astype(np.float64)
    valid = depth > 0
    z = np.where(valid, depth, np.median(depth[valid]) if valid.any() else 1.0)
    cam = np.stack([(uu - k.cx) / k.fx * z, (vv - k.cy) / k.fy * z, z], -1)
    rotvec = cv2.Rodrigues(velocity[:3, :3])[0].ravel()
    shift = velocity[:3, 3]
    sweep = exposure * (
        np.linalg.norm(rotvec) * max(k.fx, k.fy) + k.fx * np.linalg.norm(shift) / z.min()
    )
    samples = int(np.clip(np.ceil(sweep / step_px), 3, 64))
    acc = np.zeros(image.shape, np.float64)
    src = image.astype(np.float32)
    for t in np.linspace(-0.5, 0.5, samples) * exposure:
        rot = cv2.Rodrigues((rotvec * t).reshape(3, 1))[0]
        q = cam @ rot.T + shift * t  # where the point seen at this pixel lies at instant t
        zq = np.maximum(q[..., 2], 1e-3)
        mx = (k.fx * q[..., 0] / zq + k.cx).astype(np.float32)
        my = (k.fy * q[..., 1] / zq + k.cy).astype(np.float32)
        acc += cv2.remap(src, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT)
    return np.clip(acc / samples + 0.5, 0, 255).astype(np.uint8)


def blur_frame(
    image: np.ndarray,
    depth: np.ndarray,
    k: Intrinsics,
    poses: np.ndarray,
    index: int,
    exposure: float,
) -> np.ndarray:
    """Frame ``index`` of a sequence with camera-to-world ``poses``, blurred by its own motion
    over ``exposure`` of the frame interval (``image`` itself where that is 0)."""
    if exposure <= 0.0:
        return image
    return exposure_blur(image, depth, k, frame_velocity(poses, index), exposure)
