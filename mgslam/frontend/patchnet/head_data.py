"""Training data of the LK head: rendered frame pairs, augmented, as per-edge features and labels.

A host view is a random frame of a synthetic camera path ('loop' or 'line') in the room of a
seed; each target view moves from it by one of three motions: ``handheld`` (small rotation and
translation), ``fast`` (fast rotation about a random axis, handheld shake) or ``forward``
(driving-like: along the optical axis with a little yaw). Both views are rendered, then
augmented independently (gain, bias and gamma, vignetting, motion or defocus blur, noise, JPEG).
Ground truth flow and visibility of the host patch centres come from the host depth, the two
poses and the target depth (``training.gt_flow``). The LK starting guesses are the truth plus
noise of the frontend's kind (mostly below a pixel, some several pixels).
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from mgslam.data.synthetic import build_scene, camera_path, render_view, synthetic_intrinsics
from mgslam.frontend.patchnet.head import lk_stats, pair_features
from mgslam.frontend.patchnet.training import gt_flow

MOTIONS = ("handheld", "fast", "forward")
BORDER = 8


@dataclass
class EdgeData:
    """Per edge: features (n, F), ground truth minus LK target (n, 2), visible (n,), motion id."""

    feats: np.ndarray
    residual: np.ndarray
    visible: np.ndarray
    motion: np.ndarray

    @staticmethod
    def concat(parts: list[EdgeData]) -> EdgeData:
        return EdgeData(*(np.concatenate([getattr(p, f) for p in parts]) for f in _FIELDS))


_FIELDS = ("feats", "residual", "visible", "motion")


def relative_motion(kind: str, rng: np.random.Generator) -> np.ndarray:
    """A camera motion (4, 4) (target in host coordinates, optical axes) of ``kind``."""
    axis = rng.normal(size=3)
    axis /= np.linalg.norm(axis)
    if kind == "handheld":
        angle, shift = abs(rng.normal(0.0, np.radians(3.0))), rng.normal(0.0, 0.03, 3)
    elif kind == "fast":
        angle, shift = rng.uniform(np.radians(4.0), np.radians(14.0)), rng.normal(0.0, 0.02, 3)
    else:
        angle = abs(rng.normal(0.0, np.radians(2.0)))
        axis = np.array([0.1 * rng.normal(), 1.0, 0.1 * rng.normal()])
        axis /= np.linalg.norm(axis)
        shift = np.array([rng.normal(0, 0.02), rng.normal(0, 0.01), rng.uniform(0.05, 0.45)])
        if rng.random() < 0.3:
            shift[2] = -shift[2]  # the other pair direction: moving away
    m = np.eye(4)
    m[:3, :3] = cv2.Rodrigues((axis * angle).reshape(3, 1))[0]
    m[:3, 3] = shift
    return m


def augment(
    grey: np.ndarray, rng: np.random.Generator, strength: float = 1.0, vignette: float = 0.0
) -> np.ndarray:
    """A photometrically augmented copy of a grey uint8 image (``vignette``: the camera's
    radial fall-off at the corners, the same for both views of a pair)."""
    img = grey.astype(np.float32)
    h, w = img.shape
    if vignette > 0:
        yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
        r2 = ((xx - w / 2) ** 2 + (yy - h / 2) ** 2) / ((w / 2) ** 2 + (h / 2) ** 2)
        img *= 1.0 - vignette * r2
    if rng.random() < 0.8 * strength:
        gamma = np.exp(rng.normal(0.0, 0.08))
        img = 255.0 * (np.clip(img, 0, 255) / 255.0) ** gamma
        img = img * np.exp(rng.normal(0.0, 0.12)) + rng.normal(0.0, 8.0)
    u = rng.random()
    if u < 0.35 * strength:
        length = rng.uniform(1.5, 8.0)
        theta = rng.uniform(0, np.pi)
        size = int(np.ceil(length)) | 1
        kernel = np.zeros((size, size), np.float32)
        c = size // 2
        for t in np.linspace(-length / 2, length / 2, 4 * size):
            kernel[int(round(c + t * np.sin(theta))), int(round(c + t * np.cos(theta)))] = 1.0
        img = cv2.filter2D(img, -1, kernel / kernel.sum())
    elif u < 0.55 * strength:
        img = cv2.GaussianBlur(img, (0, 0), rng.uniform(0.4, 1.2))
    img += rng.normal(0.0, rng.uniform(0.0, 5.0 * strength), img.shape).astype(np.float32)
    out = np.clip(img + 0.5, 0, 255).astype(np.uint8)
    if rng.random() < 0.5 * strength:
        q = int(rng.integers(30, 96))
        _, buf = cv2.imencode(".jpg", out, [cv2.IMWRITE_JPEG_QUALITY, q])
        out = cv2.imdecode(buf, cv2.IMREAD_GRAYSCALE)
    return out


def sample_points(grey: np.ndarray, count: int, rng: np.random.Generator) -> np.ndarray:
    """Integer centres: 3/4 like the frontend's sampler (strongest gradient of 3x as many
    random candidates), 1/4 uniformly random."""
    h, w = grey.shape
    strong = count * 3 // 4
    cand = np.stack(
        [
            rng.integers(BORDER, w - BORDER, 3 * strong),
            rng.integers(BORDER, h - BORDER, 3 * strong),
        ],
        1,
    )
    g = grey.astype(np.float32)
    mag = np.abs(cv2.Sobel(g, cv2.CV_32F, 1, 0)) + np.abs(cv2.Sobel(g, cv2.CV_32F, 0, 1))
    score = mag[cand[:, 1], cand[:, 0]]
    best = cand[np.argsort(-score)[:strong]]
    rand = np.stack(
        [
            rng.integers(BORDER, w - BORDER, count - strong),
            rng.integers(BORDER, h - BORDER, count - strong),
        ],
        1,
    )
    return np.concatenate([best, rand]).astype(np.float64)


def guess_noise(n: int, rng: np.random.Generator) -> np.ndarray:
    """LK starting offsets (n, 2) px: mostly sub-pixel, some of a few pixels."""
    scale = rng.choice([0.5, 1.5, 4.0], size=n, p=[0.55, 0.3, 0.15])
    return rng.normal(size=(n, 2)) * scale[:, None]


def pair_edges(
    host: np.ndarray,
    target: np.ndarray,
    gt: np.ndarray,
    points: np.ndarray,
    visible: np.ndarray,
    lk: tuple[int, int],
    rng: np.random.Generator,
    motion: int,
) -> EdgeData:
    """Features and labels of one (augmented) pair; ``lk`` is LK's (window, levels)."""
    guess = gt + guess_noise(len(gt), rng)
    stats = lk_stats(host, target, points, guess, *lk)
    feats = pair_features(host, target, points, guess, stats)
    return EdgeData(
        feats,
        (gt - stats.forward).astype(np.float32),
        visible & stats.ok,
        np.full(len(gt), motion, dtype=np.int8),
    )


def generate(
    seeds: list[int],
    hosts_per_seed: int,
    targets_per_host: int = 3,
    augmentations: int = 2,
    points: int = 160,
    size: tuple[int, int] = (640, 480),
    lk_window: int = 13,
    lk_levels: int = 1,
    seed: int = 0,
    progress=None,
) -> EdgeData:
    """The edges of ``hosts_per_seed`` host views per room seed (all fixed by ``seed``)."""
    k = synthetic_intrinsics(*size)
    lk = (lk_window, lk_levels)
    parts: list[EdgeData] = []
    for room in seeds:
        rng = np.random.default_rng([seed, room])
        scene = build_scene(room)
        paths = {kind: camera_path(kind, 400, 15.0, room).poses for kind in ("loop", "line")}
        for _ in range(hosts_per_seed):
            poses = paths["loop" if rng.random() < 0.5 else "line"]
            pose_h = poses[rng.integers(len(poses))]
            rgb, depth_h = render_view(scene, pose_h, k, supersample=1)
            grey_h = cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY)
            for _ in range(targets_per_host):
                m = int(rng.integers(len(MOTIONS)))
                pose_t = pose_h @ relative_motion(MOTIONS[m], rng)
                rgb_t, depth_t = render_view(scene, pose_t, k, supersample=1)
                grey_t = cv2.cvtColor(rgb_t, cv2.COLOR_RGB2GRAY)
                for _ in range(augmentations):
                    pts = sample_points(grey_h, points, rng)
                    gt, visible = gt_flow(depth_h, pose_h, pose_t, depth_t, k, pts)
                    inside = (
                        (gt[:, 0] >= BORDER)
                        & (gt[:, 0] <= k.width - 1 - BORDER)
                        & (gt[:, 1] >= BORDER)
                        & (gt[:, 1] <= k.height - 1 - BORDER)
                    )
                    if inside.sum() < 8:
                        continue
                    vig = rng.uniform(0.0, 0.4) if rng.random() < 0.5 else 0.0
                    parts.append(
                        pair_edges(
                            augment(grey_h, rng, 0.5, vig),
                            augment(grey_t, rng, 1.0, vig),
                            gt[inside],
                            pts[inside],
                            visible[inside],
                            lk,
                            rng,
                            m,
                        )
                    )
            if progress is not None:
                progress()
    return EdgeData.concat(parts)


def save_edges(path, data: EdgeData) -> None:
    from mgslam.atomic import atomic_open

    with atomic_open(path, "wb") as handle:
        np.savez(handle, **{f: getattr(data, f) for f in _FIELDS})


def load_edges(path) -> EdgeData:
    with np.load(path) as z:
        return EdgeData(*(z[f] for f in _FIELDS))
