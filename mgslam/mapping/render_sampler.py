"""Render-guided patch sampling (the paper's section 3.2).

Once a map exists, the newest frame is rendered at its estimated pose; the per-pixel L1 colour
error against the image ranks candidate centres. In each cell of a grid the highest-error pixel
is taken and its neighbourhood suppressed, repeatedly, until the cell's share is filled. Without
a map (or a pose) it falls back to the random sampler.
"""

from __future__ import annotations

from collections.abc import Callable

import cv2
import numpy as np

from mgslam.frontend.sampler import RandomSampler

RenderFn = Callable[[np.ndarray, int], "np.ndarray | None"]


def choose_centres(
    error: np.ndarray, count: int, cells: tuple[int, int], radius: int, border: int
) -> np.ndarray:
    """``count`` (x, y) pixels of high ``error`` (H, W), spread over ``cells`` = (nx, ny)."""
    h, w = error.shape
    err = error.astype(np.float64).copy()
    if border > 0:
        err[:border], err[-border:], err[:, :border], err[:, -border:] = (-np.inf,) * 4
    nx, ny = cells
    ch, cw = -(-h // ny), -(-w // nx)
    padded = np.full((ny * ch, nx * cw), -np.inf)
    padded[:h, :w] = err
    quota = np.full(nx * ny, count // (nx * ny))
    # the remainder goes to the cells with the largest total error
    totals = np.where(np.isfinite(padded), padded, 0).reshape(ny, ch, nx, cw).sum((1, 3))
    quota[np.argsort(-totals.reshape(-1), kind="stable")[: count - quota.sum()]] += 1
    chosen: list[tuple[int, int]] = []
    for _ in range(int(quota.max())):
        blocks = padded.reshape(ny, ch, nx, cw).transpose(0, 2, 1, 3).reshape(nx * ny, -1)
        best = blocks.argmax(1)
        value = blocks[np.arange(nx * ny), best]
        for cell in np.nonzero((quota > 0) & np.isfinite(value))[0]:
            y = (cell // nx) * ch + best[cell] // cw
            x = (cell % nx) * cw + best[cell] % cw
            chosen.append((x, y))
            quota[cell] -= 1
            padded[
                max(y - radius, 0) : y + radius + 1, max(x - radius, 0) : x + radius + 1
            ] = -np.inf
    return np.asarray(chosen, dtype=np.float64).reshape(-1, 2)


class RenderGuidedSampler:
    """Patch centres where the map's rendering at the frame's pose is worst.

    ``render(pose, downscale)`` returns the map's RGB rendering (H/k, W/k, 3) in [0, 1], or
    None while there is no map.
    """

    def __init__(
        self,
        render: RenderFn,
        border: int = 8,
        seed: int = 0,
        cells: tuple[int, int] = (8, 6),
        radius: int = 8,
        downscale: int = 2,
    ):
        self.render = render
        self.border = border
        self.cells = cells
        self.radius = radius
        self.downscale = max(1, int(downscale))
        self.fallback = RandomSampler(border=border, seed=seed)
        self.rng = np.random.default_rng(seed)
        self.guided = 0  # frames sampled from a rendering

    def sample(self, image: np.ndarray, count: int, pose: np.ndarray | None = None) -> np.ndarray:
        rendered = None if pose is None else self.render(pose, self.downscale)
        if rendered is None:
            return self.fallback.sample(image, count, pose)
        k = self.downscale
        h, w = rendered.shape[:2]
        small = image if k == 1 else cv2.resize(image, (w, h), interpolation=cv2.INTER_AREA)
        error = np.abs(rendered - small.astype(np.float32) / 255.0).mean(axis=2)
        border = -(-self.border // k)
        centres = choose_centres(error, count, self.cells, max(1, self.radius // k), border)
        # back to full resolution, anywhere inside the chosen low-resolution pixel
        centres = (centres + 0.5) * k - 0.5
        if k > 1:
            centres += self.rng.uniform(-(k - 1) / 2, (k - 1) / 2, centres.shape)
        if len(centres) < count:  # tiny images: top up at random
            extra = self.fallback.sample(image, count - len(centres), pose)
            centres = np.concatenate([centres, extra])
        self.guided += 1
        hh, ww = image.shape[:2]
        centres[:, 0] = np.clip(centres[:, 0], self.border, ww - 1 - self.border)
        centres[:, 1] = np.clip(centres[:, 1], self.border, hh - 1 - self.border)
        return centres
