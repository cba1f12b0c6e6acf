"""The front-end window's length in frames, for the frame rate of the video."""

from __future__ import annotations

from mgslam.config import FrontendConfig

MAX_SCALE = 4.0  # 60 Hz video at the 15 Hz reference


def frames_at_rate(count: int, rate: float | None, reference: float) -> int:
    """``count`` frames at ``reference`` Hz as frames at ``rate`` Hz spanning the same time, never
    fewer than ``count`` (no rate or reference 0: ``count``).

    A 10-frame window is 0.67 s at 15 Hz but a third of a second on 31 Hz handheld video, too
    short a baseline to pin the translation (fr1/rpy, and its blurred render with flows 0.13 px
    from the truth: ATE 3.7 cm, with 20 / 25 frames 2.1; the real frames do not gain, so the
    default reference is 0). Slower video keeps the counts: a shorter patch life cost the 10 Hz
    KITTI clips. At most ``MAX_SCALE`` times ``count``: the edges a frame grow with the lifetime
    (timestamps that claim 1000 Hz would stall tracking).
    """
    if not rate or reference <= 0 or rate <= reference:
        return count
    return round(count * min(rate / reference, MAX_SCALE))  # > count before rounding


def window_frames(frontend: FrontendConfig, rate: float | None) -> tuple[int, int]:
    """The optimization window and the patch lifetime (frames) of the ``frontend`` config at
    ``rate`` Hz."""
    reference = frontend.reference_rate
    return (
        frames_at_rate(frontend.optimization_window, rate, reference),
        frames_at_rate(frontend.patch_lifetime, rate, reference),
    )
