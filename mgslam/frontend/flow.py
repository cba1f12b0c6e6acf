"""Patch flow: per patch-to-frame edge a target pixel (reprojection + residual) and a confidence.

The classical implementation is pyramidal Lucas-Kanade (OpenCV): each patch is aligned from its
host frame into the target frame, starting at its current reprojection; the confidence falls with
the forward-backward disagreement and the photometric error.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import cv2
import numpy as np

from mgslam.errors import MgslamError
from mgslam.frontend.flow_types import FlowResult, PatchFlow
from mgslam.frontend.lk import LK_CRITERIA, PairRunner, lk_align, pair_selections


class LKFlow:
    """Lucas-Kanade patch flow from the host frame to the target frame.

    ``images`` maps frame ids to grey uint8 images. ``levels`` pyramid levels with a ``window``
    pixel window; ``fb_threshold`` px of forward-backward error and ``photo_threshold`` grey levels
    of mean patch difference each halve the confidence; ``backward`` False skips the
    forward-backward check (photometric confidence only). The (host, target) pairs of one
    ``predict`` call run on as many threads as OpenCV is allowed (OpenCV releases the GIL).
    """

    def __init__(
        self,
        window: int = 21,
        levels: int = 3,
        fb_threshold: float = 1.0,
        photo_threshold: float = 20.0,
        backward: bool = True,
    ):
        self.window = (window, window)
        self.levels = levels
        self.fb_threshold = fb_threshold
        self.photo_threshold = photo_threshold
        self.backward = backward
        self.criteria = LK_CRITERIA
        self._pairs = PairRunner("lk")

    def _lk(
        self, src: np.ndarray, dst: np.ndarray, points: np.ndarray, guess: np.ndarray, levels: int
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        return lk_align(src, dst, points, guess, self.window, levels, self.criteria)

    def track(
        self, src: np.ndarray, dst: np.ndarray, points: np.ndarray, guess: np.ndarray | None = None
    ) -> FlowResult:
        """Align ``points`` of ``src`` into ``dst`` (starting at ``guess``) with a confidence."""
        points = np.asarray(points, dtype=np.float64).reshape(-1, 2)
        if len(points) == 0:
            return FlowResult(np.zeros((0, 2)), np.zeros(0))
        guess = points if guess is None else np.asarray(guess, dtype=np.float64).reshape(-1, 2)
        h, w = dst.shape[:2]
        forward, ok, photo = self._lk(src, dst, points, guess, self.levels)
        photo = np.where(np.isfinite(photo), np.minimum(photo, 1e6), 1e6)
        conf = 1.0 / (1.0 + (photo / self.photo_threshold) ** 2)
        if self.backward:
            back, ok_b, _ = self._lk(dst, src, forward, points, self.levels)
            fb = np.linalg.norm(back - points, axis=1)
            fb = np.where(np.isfinite(fb), np.minimum(fb, 1e6), 1e6)
            conf *= 1.0 / (1.0 + (fb / self.fb_threshold) ** 2)
            ok &= ok_b
        inside = (
            (forward[:, 0] >= 0)
            & (forward[:, 0] <= w - 1)
            & (forward[:, 1] >= 0)
            & (forward[:, 1] <= h - 1)
        )
        conf = np.where(ok & inside, conf, 0.0)
        forward = np.where(np.isfinite(forward), forward, guess)
        return FlowResult(forward, conf)

    def predict(
        self,
        images: Mapping[int, np.ndarray],
        hosts: np.ndarray,
        targets: np.ndarray,
        centres: np.ndarray,
        reprojections: np.ndarray,
    ) -> FlowResult:
        hosts = np.asarray(hosts)
        targets = np.asarray(targets)
        out = np.zeros((len(hosts), 2))
        conf = np.zeros(len(hosts))
        selections = pair_selections(hosts, targets)

        def track(sel: np.ndarray) -> FlowResult:
            host, target = int(hosts[sel[0]]), int(targets[sel[0]])
            return self.track(images[host], images[target], centres[sel], reprojections[sel])

        results = self._pairs.map(track, selections)
        for sel, result in zip(selections, results, strict=True):
            out[sel] = result.targets
            conf[sel] = result.confidence
        return FlowResult(out, conf)


def to_grey(image: np.ndarray) -> np.ndarray:
    """RGB uint8 to the grey uint8 image the flow works on."""
    return cv2.cvtColor(image, cv2.COLOR_RGB2GRAY) if image.ndim == 3 else image


def make_flow(config: Mapping, device: Any = "cpu") -> PatchFlow:
    """The patch flow named by ``config['kind']`` (the flow section of the config); the patch
    network runs on the torch ``device``."""
    kind = config["kind"]
    if kind == "lk":
        return LKFlow(
            window=config["lk_window"],
            levels=config["lk_levels"],
            fb_threshold=config["fb_threshold"],
            photo_threshold=config["photo_threshold"],
        )
    if kind in ("learned", "dpvo"):
        from mgslam.frontend.patchnet import make_learned_flow

        return make_learned_flow(kind, config, device)
    raise MgslamError(f"flow {kind!r} is not available (known: lk, learned, dpvo)")
