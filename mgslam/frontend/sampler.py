"""Patch centroid samplers: a pluggable strategy of the frontend."""

from __future__ import annotations

from typing import Protocol

import numpy as np


class PatchSampler(Protocol):
    """Chooses ``count`` patch centres (x, y) on an RGB image.

    ``pose`` is the frame's current camera-to-world estimate (None during initialization); a
    render-guided sampler renders the map there.
    """

    def sample(
        self, image: np.ndarray, count: int, pose: np.ndarray | None = None
    ) -> np.ndarray: ...


class RandomSampler:
    """DPVO's random centroids, kept ``border`` pixels from the image edge.

    Centres on flat image regions cannot be tracked, so candidates are drawn at random and the
    ``count`` with the strongest local gradient among ``oversample`` times as many are kept.
    """

    def __init__(self, border: int = 8, seed: int = 0, oversample: int = 3):
        self.border = border
        self.oversample = max(1, oversample)
        self.rng = np.random.default_rng(seed)

    def sample(self, image: np.ndarray, count: int, pose: np.ndarray | None = None) -> np.ndarray:
        h, w = image.shape[:2]
        b = self.border
        n = count * self.oversample
        xs = self.rng.integers(b, w - b, size=n)
        ys = self.rng.integers(b, h - b, size=n)
        if self.oversample > 1:

            def grey(y: np.ndarray, x: np.ndarray) -> np.ndarray:  # only where it is needed
                values = image[y, x].astype(np.float64)
                return values.mean(axis=-1) if image.ndim == 3 else values

            gx = np.abs(grey(ys, np.minimum(xs + 2, w - 1)) - grey(ys, np.maximum(xs - 2, 0)))
            gy = np.abs(grey(np.minimum(ys + 2, h - 1), xs) - grey(np.maximum(ys - 2, 0), xs))
            keep = np.argsort(-(gx + gy), kind="stable")[:count]
            xs, ys = xs[keep], ys[keep]
        return np.stack([xs, ys], axis=1).astype(np.float64)
