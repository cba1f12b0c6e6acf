"""A compact learned head on Lucas-Kanade: per edge a flow correction and a 2-D confidence.

Forward LK (the LK flow's window and levels) gives each edge a target; around it a few cheap
features are measured (normalized cross-correlation of the host patch over a 5 x 5 window of
offsets in the target, the gradient structure tensors and contrast of the host patch and of
the target patch, LK's photometric error, how far LK moved). LK runs forward only: the
correlation features take the place of the forward-backward check. A small MLP maps
them to a correction ``(dx, dy)`` of the LK target, a log-variance per image axis and the logit
of the edge being an inlier (visible, LK within ``INLIER_PX`` of the truth). It was trained with
a Gaussian negative log-likelihood (tools/train_patchnet.py --model head), so
``exp(-logvar)`` are inverse variances in px^-2.

The factor weight per axis is ``p_inlier * s^2 / (s^2 + var)`` with ``s`` = ``sigma`` px: an
inverse variance relative to ``s^2``, saturating at 1 for edges more precise than ``s`` (the
form of LK's own ``1 / (1 + fb^2)``). The scalar confidence (gating, initialization) is the
same with the mean variance of both axes.

Inference is numpy and OpenCV only (a 2-layer MLP on 52 features per edge); weights: ``.npz``.
"""

from __future__ import annotations

import json
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from mgslam.errors import MgslamError
from mgslam.frontend.flow_types import FlowResult
from mgslam.frontend.lk import PairRunner, lk_align, pair_selections

PATCH = 7  # host patch side (px) of the correlation features
RADIUS = 2  # correlation offsets -RADIUS..RADIUS per axis, at each of the two levels
INLIER_PX = 2.0  # an edge whose LK target is this close to the truth counts as an inlier
MAX_CORRECTION = 2.0  # px per axis: the head refines LK, it does not replace it
WEIGHTS_DIR = Path(__file__).resolve().parent  # shipped heads: package data *.npz here
DEFAULT_HEAD = "lk_head"
CHUNK_EDGES = 128  # fewest edges per thread of the head's features and MLP

_SIDE = PATCH + 2 * RADIUS
_OFF = np.arange(_SIDE, dtype=np.float32) - (_SIDE - 1) / 2.0
_EPS = 1e-6


@dataclass
class LKStats:
    """What forward LK says about n edges: targets, photometric error, status."""

    forward: np.ndarray  # (n, 2)
    photo: np.ndarray  # (n,) LK's error (mean absolute patch difference)
    ok: np.ndarray  # (n,) bool: tracked and inside the target


def lk_stats(
    src: np.ndarray,
    dst: np.ndarray,
    points: np.ndarray,
    guess: np.ndarray,
    window: int = 13,
    levels: int = 1,
) -> LKStats:
    """Forward LK of ``points`` from ``src`` into ``dst`` starting at ``guess`` (no backward
    pass: the head's correlation features take the place of the forward-backward check)."""
    forward, ok, photo = lk_align(src, dst, points, guess, (window, window), levels)
    h, w = dst.shape[:2]
    ok &= np.isfinite(forward).all(axis=1)
    forward = np.where(np.isfinite(forward), forward, guess)
    ok &= (forward[:, 0] >= 0) & (forward[:, 0] <= w - 1)
    ok &= (forward[:, 1] >= 0) & (forward[:, 1] <= h - 1)
    photo = np.where(np.isfinite(photo), np.clip(photo, 0.0, 1e3), 1e3)
    return LKStats(forward, photo, ok)


def _sample(image: np.ndarray, centres: np.ndarray, side: int) -> np.ndarray:
    """Bilinear ``side`` x ``side`` windows (n, side, side) float32 centred on ``centres``."""
    off = np.arange(side, dtype=np.float32) - (side - 1) / 2.0
    c = centres.astype(np.float32)
    n = len(c)
    mx = np.broadcast_to(c[:, 0, None, None] + off[None, None, :], (n, side, side))
    my = np.broadcast_to(c[:, 1, None, None] + off[None, :, None], (n, side, side))
    out = cv2.remap(
        image,
        np.ascontiguousarray(mx).reshape(n * side, side),
        np.ascontiguousarray(my).reshape(n * side, side),
        cv2.INTER_LINEAR,
        borderMode=cv2.BORDER_REPLICATE,
    )
    return out.reshape(n, side, side).astype(np.float32)


def _box(values: np.ndarray) -> np.ndarray:
    """Sums of every PATCH x PATCH box of (n, S, S) -> (n, 2R+1, 2R+1) (separable sums)."""
    k = 2 * RADIUS + 1
    rows = values[:, :, 0:k].copy()
    for i in range(1, PATCH):
        rows += values[:, :, i : i + k]
    out = rows[:, 0:k].copy()
    for i in range(1, PATCH):
        out += rows[:, i : i + k]
    return out


def _ncc(host: np.ndarray, window: np.ndarray) -> np.ndarray:
    """NCC (n, 2R+1, 2R+1) of host patches (n, P, P) at every offset of windows (n, S, S)."""
    hc = host - host.mean(axis=(1, 2), keepdims=True)
    hn = np.sqrt((hc * hc).sum(axis=(1, 2))) + _EPS
    k = 2 * RADIUS + 1
    dot = np.empty((len(host), k, k), np.float32)
    for dy in range(k):  # sum((w - mean) * hc) = sum(w * hc) since hc has zero mean
        for dx in range(k):
            dot[:, dy, dx] = np.einsum(
                "nij,nij->n", window[:, dy : dy + PATCH, dx : dx + PATCH], hc
            )
    s1, s2 = _box(window), _box(window * window)
    var = np.maximum(s2 - s1 * s1 / (PATCH * PATCH), 0.0)
    return dot / (hn[:, None, None] * (np.sqrt(var) + _EPS))


def _surface(ncc: np.ndarray) -> list[np.ndarray]:
    """Summaries of an NCC surface (n, 5, 5): peak, curvatures, sub-pixel offsets, ambiguity."""
    r = RADIUS
    c0 = ncc[:, r, r]
    cxm, cxp = ncc[:, r, r - 1], ncc[:, r, r + 1]
    cym, cyp = ncc[:, r - 1, r], ncc[:, r + 1, r]
    kx = cxm - 2 * c0 + cxp
    ky = cym - 2 * c0 + cyp
    sx = np.clip(0.5 * (cxm - cxp) / np.where(kx < -_EPS, kx, -_EPS), -1.5, 1.5)
    sy = np.clip(0.5 * (cym - cyp) / np.where(ky < -_EPS, ky, -_EPS), -1.5, 1.5)
    flat = ncc.reshape(len(ncc), -1)
    best = flat.argmax(axis=1)
    ring = ncc.copy()
    ring[:, r - 1 : r + 2, r - 1 : r + 2] = -1.0
    side = ncc.shape[1]
    return [
        c0,
        kx,
        ky,
        sx,
        sy,
        (best % side - r).astype(np.float32),
        (best // side - r).astype(np.float32),
        flat.max(axis=1) - c0,
        ring.reshape(len(ncc), -1).max(axis=1) - c0,
    ]


def _structure(patch: np.ndarray) -> list[np.ndarray]:
    """Gradient structure of patches (n, P, P): log sums of gx^2, gy^2, eigenvalues, coherence."""
    gx = 0.5 * (patch[:, 1:-1, 2:] - patch[:, 1:-1, :-2])
    gy = 0.5 * (patch[:, 2:, 1:-1] - patch[:, :-2, 1:-1])
    sxx = (gx * gx).sum(axis=(1, 2))
    syy = (gy * gy).sum(axis=(1, 2))
    sxy = (gx * gy).sum(axis=(1, 2))
    tr, det = sxx + syy, sxx * syy - sxy * sxy
    disc = np.sqrt(np.maximum(0.25 * tr * tr - det, 0.0))
    l1, l2 = 0.5 * tr + disc, np.maximum(0.5 * tr - disc, 0.0)
    return [
        np.log1p(sxx),
        np.log1p(syy),
        np.log1p(l1),
        np.log1p(l2),
        sxy / (np.sqrt(sxx * syy) + 1.0),
    ]


def edge_features(
    host: np.ndarray,
    window: np.ndarray,
    points: np.ndarray,
    guess: np.ndarray,
    stats: LKStats,
    shape: tuple[int, int],
) -> np.ndarray:
    """The head's input (n, N_FEATURES) float32 for n edges: host patches (n, P, P) around
    ``points``, target windows (n, S, S) around the LK targets, target image ``shape`` (h, w)."""
    fwd = stats.forward
    ncc = _ncc(host, window)
    centre = window[:, RADIUS : RADIUS + PATCH, RADIUS : RADIUS + PATCH]
    h_std, t_std = host.std(axis=(1, 2)), centre.std(axis=(1, 2))
    moved = np.hypot(*(fwd - guess).T)
    flow = np.hypot(*(fwd - points).T)
    h, w = shape
    border = np.minimum.reduce([fwd[:, 0], fwd[:, 1], w - 1 - fwd[:, 0], h - 1 - fwd[:, 1]])
    cols = [
        *_surface(ncc),
        *_structure(host),
        *_structure(centre),
        np.log1p(h_std),
        np.log1p(t_std),
        (centre.mean(axis=(1, 2)) - host.mean(axis=(1, 2))) / 64.0,
        np.log1p(stats.photo),
        np.log1p(moved),
        np.log1p(flow),
        np.log1p(np.maximum(border, 0.0)),
        stats.ok.astype(np.float32),
    ]
    feats = np.concatenate([np.stack(cols, axis=1), ncc.reshape(len(fwd), -1)], axis=1)
    return np.nan_to_num(feats.astype(np.float32), nan=0.0, posinf=0.0, neginf=0.0)


def pair_features(
    src: np.ndarray, dst: np.ndarray, points: np.ndarray, guess: np.ndarray, stats: LKStats
) -> np.ndarray:
    """``edge_features`` of the edges of one frame pair (grey images)."""
    return edge_features(
        _sample(src, points, PATCH),
        _sample(dst, stats.forward, _SIDE),
        points,
        guess,
        stats,
        dst.shape[:2],
    )


N_FEATURES = 9 + 5 * 2 + 8 + (2 * RADIUS + 1) ** 2


@dataclass
class HeadModel:
    """The MLP: standardize, two tanh-free ReLU layers, 5 outputs (dx, dy, logvar x/y, logit)."""

    mean: np.ndarray
    scale: np.ndarray
    layers: list[tuple[np.ndarray, np.ndarray]]
    meta: dict = field(default_factory=dict)

    def __call__(self, feats: np.ndarray) -> np.ndarray:
        x = np.ascontiguousarray((feats - self.mean) / self.scale, dtype=np.float32)
        for i, (wt, b) in enumerate(self.layers):
            # OpenCV's gemm: numpy's threaded BLAS stalls on small products on a busy machine
            x = cv2.gemm(x, wt, 1.0, None, 0.0) + b
            if i < len(self.layers) - 1:
                np.maximum(x, 0.0, out=x)
        return x

    def save(self, path: str | Path) -> None:
        arrays = {"mean": self.mean, "scale": self.scale}
        for i, (wt, b) in enumerate(self.layers):
            arrays[f"w{i}"], arrays[f"b{i}"] = wt, b
        with open(path, "wb") as handle:
            np.savez(handle, meta=np.array(json.dumps(self.meta)), **arrays)

    @classmethod
    def load(cls, path: str | Path) -> HeadModel:
        try:
            with np.load(path) as z:
                layers, i = [], 0
                while f"w{i}" in z:
                    layers.append((z[f"w{i}"].astype(np.float32), z[f"b{i}"].astype(np.float32)))
                    i += 1
                meta = json.loads(str(z["meta"]))
                model = cls(z["mean"].astype(np.float32), z["scale"].astype(np.float32), layers)
        except (OSError, ValueError, KeyError) as exc:
            raise MgslamError(f"not an LK head checkpoint ({exc})", str(path)) from exc
        model.meta = meta
        if not layers or layers[0][0].shape[0] != N_FEATURES or len(model.mean) != N_FEATURES:
            raise MgslamError("LK head checkpoint does not match the features", str(path))
        return model


def head_path(name: str) -> Path:
    """The shipped head weights called ``name`` (or ``name`` itself if it is a file)."""
    p = Path(name)
    if p.suffix == ".npz" and p.is_file():
        return p
    shipped = WEIGHTS_DIR / f"{name}.npz"
    if not shipped.is_file():
        known = sorted(f.stem for f in WEIGHTS_DIR.glob("*.npz"))
        raise MgslamError(f"no LK head called {name!r} (shipped: {', '.join(known) or 'none'})")
    return shipped


def decode(out: np.ndarray, sigma: float) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Network outputs (n, 5) -> correction (n, 2), log-variance (n, 2), weights (n, 2), conf."""
    corr = np.clip(out[:, :2], -MAX_CORRECTION, MAX_CORRECTION)
    logvar = np.clip(out[:, 2:4], -8.0, 8.0)
    p = 1.0 / (1.0 + np.exp(-np.clip(out[:, 4], -30, 30)))
    s2 = sigma * sigma
    weights = p[:, None] * s2 / (s2 + np.exp(logvar))
    conf = p * s2 / (s2 + np.exp(logvar).mean(axis=1))
    return corr, logvar, weights, conf


class LKHeadFlow:
    """``PatchFlow``: forward LK (``window`` px, ``levels`` pyramid levels) refined and
    weighted by a ``HeadModel``.

    LK runs per (host, target) pair, on OpenCV's threads like ``LKFlow``; features and the MLP
    run once over all edges of the call. ``two_d`` False gives the factors the scalar
    confidence only (``weights`` None).
    """

    def __init__(
        self,
        model: HeadModel,
        window: int = 13,
        levels: int = 1,
        sigma: float = 0.5,
        two_d: bool = True,
    ):
        self.model = model
        self.window, self.levels = int(window), int(levels)
        self.sigma = float(sigma)
        self.two_d = two_d
        self._pairs = PairRunner("lkhead")

    def outputs(
        self,
        images: Mapping[int, np.ndarray],
        hosts: np.ndarray,
        targets: np.ndarray,
        centres: np.ndarray,
        guesses: np.ndarray,
    ) -> tuple[LKStats, np.ndarray]:
        """LK statistics of every edge and the head's raw outputs (E, 5)."""
        hosts, targets = np.asarray(hosts), np.asarray(targets)
        centres = np.asarray(centres, dtype=np.float64).reshape(-1, 2)
        guesses = np.asarray(guesses, dtype=np.float64).reshape(-1, 2)
        n = len(hosts)
        selections = pair_selections(hosts, targets)

        def one(sel: np.ndarray) -> tuple[LKStats, np.ndarray, np.ndarray]:
            src, dst = images[int(hosts[sel[0]])], images[int(targets[sel[0]])]
            st = lk_stats(src, dst, centres[sel], guesses[sel], self.window, self.levels)
            return st, _sample(src, centres[sel], PATCH), _sample(dst, st.forward, _SIDE)

        parts = self._pairs.map(one, selections)
        stats = LKStats(np.zeros((n, 2)), np.zeros(n), np.zeros(n, bool))
        host = np.zeros((n, PATCH, PATCH), np.float32)
        window = np.zeros((n, _SIDE, _SIDE), np.float32)
        shape = np.zeros((n, 2))
        for sel, (st, hp, win) in zip(selections, parts, strict=True):
            stats.forward[sel], stats.photo[sel], stats.ok[sel] = st.forward, st.photo, st.ok
            host[sel], window[sel] = hp, win
            shape[sel] = images[int(targets[sel[0]])].shape[:2]
        if n == 0:
            return stats, np.zeros((0, 5), np.float32)

        def head(rows: np.ndarray) -> np.ndarray:
            st = LKStats(stats.forward[rows], stats.photo[rows], stats.ok[rows])
            size = (shape[rows, 0], shape[rows, 1])
            feats = edge_features(host[rows], window[rows], centres[rows], guesses[rows], st, size)
            return self.model(feats)

        # features and MLP in row chunks on the pair threads (numpy and OpenCV release the GIL)
        chunks = np.array_split(np.arange(n), max(1, min(cv2.getNumThreads(), n // CHUNK_EDGES)))
        return stats, np.concatenate(self._pairs.map(head, chunks))

    def predict(
        self,
        images: Mapping[int, np.ndarray],
        hosts: np.ndarray,
        targets: np.ndarray,
        centres: np.ndarray,
        reprojections: np.ndarray,
    ) -> FlowResult:
        stats, out = self.outputs(images, hosts, targets, centres, reprojections)
        corr, _, weights, conf = decode(out, self.sigma)
        flow = stats.forward + corr
        for t in np.unique(targets):  # keep targets inside their image
            sel = np.asarray(targets) == t
            h, w = images[int(t)].shape[:2]
            flow[sel, 0] = np.clip(flow[sel, 0], 0, w - 1)
            flow[sel, 1] = np.clip(flow[sel, 1], 0, h - 1)
        conf = np.where(stats.ok, conf, 0.0)
        weights = np.where(stats.ok[:, None], weights, 0.0)
        return FlowResult(flow, conf, weights if self.two_d else None)


def make_head_flow(config: Mapping, weights: str = "") -> LKHeadFlow:
    """The LK head flow of the flow config (``head``, ``head_sigma``, ``head_2d``, LK keys)."""
    model = HeadModel.load(head_path(weights or str(config.get("head") or DEFAULT_HEAD)))
    return LKHeadFlow(
        model,
        window=int(config.get("lk_window", 13)),
        levels=int(config.get("lk_levels", 1)),
        sigma=float(config.get("head_sigma", 0.5)),
        two_d=bool(config.get("head_2d", False)),
    )
