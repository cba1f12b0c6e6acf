"""Weighted patch reprojection factors (DPVO's bundle-adjustment objective) for GTSAM.

A patch hosted by frame ``i`` has pixel centre ``p = (u, v)`` and inverse depth ``d``. With the
bearing ``b = [(u - cx) / fx, (v - cy) / fy, 1]`` the patch is the homogeneous point ``(b, d)`` in
the host camera, and its image in frame ``j`` is ``q = R_ji b + t_ji d`` projected by the pinhole
model. This stays finite as ``d -> 0`` (points at infinity). The error of one edge is
``sqrt(w) * (proj(q) - target)``. A host frame's patch inverse depths form one vector variable.

Poses are camera-to-world ``gtsam.Pose3`` values; Jacobians follow gtsam's tangent convention:
right perturbation ``T * Expmap(xi)`` with ``xi = (omega, v)``. Inverse depths are 1-vectors.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from itertools import pairwise
from typing import Protocol

import gtsam
import numpy as np

from mgslam.geometry import relative_motion

# Smallest accepted target depth relative to the host depth (the homogeneous z of ``q``, which
# equals Z_target / Z_host for positive inverse depth). Same threshold as DPVO's MIN_DEPTH.
MIN_DEPTH_RATIO = 0.2


class _HasIntrinsics(Protocol):
    fx: float
    fy: float
    cx: float
    cy: float


Calib = Sequence[float] | np.ndarray | _HasIntrinsics
PoseLike = gtsam.Pose3 | np.ndarray


def calib_tuple(calib: Calib) -> tuple[float, float, float, float]:
    """``(fx, fy, cx, cy)`` from a 4-sequence or an object with those attributes (Intrinsics)."""
    if hasattr(calib, "fx"):
        values = (calib.fx, calib.fy, calib.cx, calib.cy)  # type: ignore[union-attr]
    else:
        values = tuple(np.asarray(calib, dtype=np.float64).ravel())
    if len(values) != 4:
        raise ValueError(f"calib must be (fx, fy, cx, cy), got {len(values)} values")
    fx, fy, cx, cy = (float(x) for x in values)
    if not (fx > 0 and fy > 0) or not np.isfinite([fx, fy, cx, cy]).all():
        raise ValueError(f"invalid calibration (fx, fy, cx, cy) = {(fx, fy, cx, cy)}")
    return fx, fy, cx, cy


def bearings(calib: Calib, pixels: np.ndarray) -> np.ndarray:
    """Normalized homogeneous rays ``[(u - cx) / fx, (v - cy) / fy, 1]`` (n, 3) of pixels (n, 2)."""
    fx, fy, cx, cy = calib_tuple(calib)
    pixels = np.asarray(pixels, dtype=np.float64).reshape(-1, 2)
    out = np.ones((pixels.shape[0], 3))
    out[:, 0] = (pixels[:, 0] - cx) / fx
    out[:, 1] = (pixels[:, 1] - cy) / fy
    return out


def _pose_rt(pose: PoseLike) -> tuple[np.ndarray, np.ndarray]:
    m = pose.matrix() if isinstance(pose, gtsam.Pose3) else np.asarray(pose, dtype=np.float64)
    if m.shape != (4, 4):
        raise ValueError(f"pose must be a gtsam.Pose3 or a 4x4 matrix, got shape {m.shape}")
    return m[:3, :3], m[:3, 3]


def _project(
    r_ji: np.ndarray,
    t_ji: np.ndarray,
    inv_depths: np.ndarray,
    fxy: tuple[float, float, float, float],
    rays: np.ndarray,
    jacobians: bool,
    targets: np.ndarray,
    min_depth: float,
) -> tuple[np.ndarray, np.ndarray | None, np.ndarray | None, np.ndarray]:
    """Core vectorized pass on the relative motion (one (3, 3), (3,) pair, or one per edge:
    (n, 3, 3), (n, 3)) and precomputed rays; elementwise, as numpy is slow on stacks of tiny
    matrix products.

    Returns ``(residual (n, 2), J_pose (n, 2, 12) = [J_host | J_target], J_depth (n, 2),
    valid)``; the Jacobians are computed only when ``jacobians`` is set.
    """
    fx, fy, cx, cy = fxy
    d = inv_depths
    r_ji, t_ji = r_ji.reshape(-1, 3, 3), t_ji.reshape(-1, 3)
    # rays are (x, y, 1)
    q = r_ji[:, :, 0] * rays[:, :1] + r_ji[:, :, 1] * rays[:, 1:2] + r_ji[:, :, 2]
    q += d[:, None] * t_ji
    valid = (q[:, 2] > min_depth) & np.isfinite(q).all(axis=1)
    all_valid = bool(valid.all())
    if not all_valid:  # keep NaN/inf of invalid edges out of the arithmetic below
        q[~valid] = 0.0
        d = np.where(valid, d, 0.0)
    iz = 1.0 / np.where(valid, q[:, 2], np.inf)  # 0 on invalid edges
    xy = q[:, :2] * iz[:, None]
    res = xy * (fx, fy) + (cx, cy) - targets
    if not all_valid:
        res[~valid] = 0.0
    if not jacobians:
        return res, None, None, valid
    # d proj / d q; its rows are dp_k = f_k iz (e_k - xy_k e_z); zero on invalid edges.
    fiz = iz[:, None] * (fx, fy)
    dp = np.zeros((q.shape[0], 2, 3))
    dp[:, 0, 0] = fiz[:, 0]
    dp[:, 1, 1] = fiz[:, 1]
    dp[:, :, 2] = -fiz * xy
    a = fiz[:, :, None] * (r_ji[:, :2, :] - xy[:, :, None] * r_ji[:, 2:3, :])  # dp @ R_ji
    j_pose = np.empty((q.shape[0], 2, 12))
    # Host, T_wi Exp(omega, v): dq = R_ji (omega x b + d v); a_k (omega x b) = (b x a_k) omega.
    j_pose[:, :, 0:3] = np.cross(rays[:, None, :], a)
    j_pose[:, :, 3:6] = a * d[:, None, None]
    # Target, T_wj Exp(omega, v): dq = q x omega - d v; dp_k (q x omega) = (dp_k x q) omega.
    j_pose[:, :, 6:9] = np.cross(dp, q[:, None, :])
    j_pose[:, :, 9:12] = dp * -d[:, None, None]
    j_depth = fiz * (t_ji[:, :2] - xy * t_ji[:, 2:])  # dp @ t_ji
    if not all_valid:
        j_pose[~valid] = 0.0
        j_depth[~valid] = 0.0
    return res, j_pose, j_depth, valid


def reprojection_residuals(
    T_host: PoseLike,  # noqa: N803 - pose naming convention
    T_target: PoseLike,  # noqa: N803
    inv_depths: np.ndarray,
    calib: Calib,
    host_pixels: np.ndarray,
    targets: np.ndarray,
    min_depth: float = MIN_DEPTH_RATIO,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Unweighted reprojection residuals of n patches of ``T_host`` in ``T_target``.

    Returns ``(residual (n, 2), J_host (n, 2, 6), J_target (n, 2, 6), J_depth (n, 2),
    valid (n,))``; residual = projection - target in pixels. Pose Jacobians are w.r.t. gtsam's
    right perturbation ``(omega, v)`` of each camera-to-world pose. An edge is valid when the
    homogeneous target depth (``Z_target / Z_host``) exceeds ``min_depth``; invalid edges have
    zero residual and Jacobians.
    """
    m_host = np.eye(4)
    m_target = np.eye(4)
    m_host[:3, :3], m_host[:3, 3] = _pose_rt(T_host)
    m_target[:3, :3], m_target[:3, 3] = _pose_rt(T_target)
    d = np.asarray(inv_depths, dtype=np.float64).ravel()
    tg = np.asarray(targets, dtype=np.float64).reshape(-1, 2)
    rays = bearings(calib, host_pixels)
    if not (rays.shape[0] == d.shape[0] == tg.shape[0]):
        raise ValueError(
            f"inconsistent edge counts: {rays.shape[0]} pixels, {d.shape[0]} depths, "
            f"{tg.shape[0]} targets"
        )
    res, jp, jd, valid = _project(
        *relative_motion(m_host, m_target), d, calib_tuple(calib), rays, True, tg, min_depth
    )
    assert jp is not None and jd is not None
    return res, jp[:, :, :6].copy(), jp[:, :, 6:].copy(), jd, valid


def huber_weights(norms: np.ndarray, threshold: float) -> np.ndarray:
    """IRLS Huber weights: 1 for ``norm <= threshold``, ``threshold / norm`` beyond; all 1 if 0."""
    norms = np.asarray(norms, dtype=np.float64)
    if threshold <= 0:
        return np.ones_like(norms)
    return np.where(norms > threshold, threshold / np.maximum(norms, 1e-300), 1.0)


class PairEdges:
    """The n edges from host frame patches into one target frame, ready to linearize.

    ``slots`` index the patches in the host's inverse-depth vector (one ``m``-vector variable per
    host frame); ``weights`` are the flow confidences, (n,) for both image axes alike or (n, 2)
    per axis (x, y). The object keeps its own copies.
    """

    def __init__(
        self,
        calib: Calib,
        slots: np.ndarray,
        host_pixels: np.ndarray,
        targets: np.ndarray,
        weights: np.ndarray,
        huber: float = 0.0,
        min_depth: float = MIN_DEPTH_RATIO,
    ):
        self.fxy = calib_tuple(calib)
        self.slots = np.array(slots, dtype=np.int64).ravel()
        self.rays = bearings(self.fxy, host_pixels)
        self.targets = np.array(targets, dtype=np.float64).reshape(-1, 2)
        w = np.asarray(weights, dtype=np.float64)
        w = w.reshape(-1, 2) if w.ndim == 2 else w.ravel()
        n = len(self.slots)
        if n == 0:
            raise ValueError("a pair factor needs at least one edge")
        if not (self.rays.shape[0] == self.targets.shape[0] == w.shape[0] == n):
            raise ValueError(
                f"inconsistent edge counts: {n} slots, {self.rays.shape[0]} pixels, "
                f"{self.targets.shape[0]} targets, {w.shape[0]} weights"
            )
        if len(np.unique(self.slots)) != n or (self.slots < 0).any():
            raise ValueError("depth slots must be unique and non-negative")
        if not np.isfinite(self.rays).all() or not np.isfinite(self.targets).all():
            raise ValueError("host pixels and targets must be finite")
        if not np.isfinite(w).all() or (w < 0).any():
            raise ValueError("weights must be finite and >= 0")
        self.sqrt_w = np.sqrt(w)
        self.huber = float(huber)
        self.min_depth = float(min_depth)

    def __len__(self) -> int:
        return len(self.slots)

    def whitened(
        self, m_host: np.ndarray, m_target: np.ndarray, depths: np.ndarray, jacobians: bool
    ) -> tuple[np.ndarray, np.ndarray | None, np.ndarray | None]:
        """Weighted (and Huber-scaled) residuals (n, 2) and Jacobians (n, 2, 12), (n, 2)."""
        if self.slots.max() >= len(depths):
            raise ValueError(f"slot {self.slots.max()} outside a {len(depths)}-vector of depths")
        res, jp, jd, _ = _project(
            *relative_motion(m_host, m_target),
            np.asarray(depths, dtype=np.float64)[self.slots],
            self.fxy,
            self.rays,
            jacobians,
            self.targets,
            self.min_depth,
        )
        return _whiten(res, jp, jd, self.sqrt_w, self.huber)

    def hessian(
        self,
        keys: tuple[int, int, int],
        m_host: np.ndarray,
        m_target: np.ndarray,
        depths: np.ndarray,
    ) -> gtsam.HessianFactor:
        """The Gauss-Newton quadratic of these edges at the given estimate (a HessianFactor).

        Equals the linearization of ``make_pair_factor``; built directly from the per-edge
        Jacobians, so the dense 2n x (12 + m) Jacobian never exists.
        """
        return pair_quadratics([self], [(m_host, m_target, depths)])[0].factor(keys)


def _whiten(
    res: np.ndarray,
    jp: np.ndarray | None,
    jd: np.ndarray | None,
    sqrt_w: np.ndarray,
    huber: float,
) -> tuple[np.ndarray, np.ndarray | None, np.ndarray | None]:
    """Scale residuals and Jacobians by the confidence and the Huber IRLS weight (in place).

    ``sqrt_w`` is (n,) (both axes alike) or (n, 2) (per axis)."""
    if sqrt_w.ndim == 2:
        res *= sqrt_w
        if huber > 0:
            huber_w = np.sqrt(huber_weights(np.hypot(res[:, 0], res[:, 1]), huber))
            res *= huber_w[:, None]
            sqrt_w = sqrt_w * huber_w[:, None]
        if jp is not None and jd is not None:
            jp *= sqrt_w[:, :, None]
            jd *= sqrt_w
        return res, jp, jd
    scale = sqrt_w
    if huber > 0:
        norms = scale * np.hypot(res[:, 0], res[:, 1])
        scale = scale * np.sqrt(huber_weights(norms, huber))
    res *= scale[:, None]
    if jp is not None and jd is not None:
        jp *= scale[:, None, None]
        jd *= scale[:, None]
    return res, jp, jd


@dataclass
class PairQuadratic:
    """The Gauss-Newton quadratic of one edge batch: Hessian blocks, gradient and error."""

    pose: np.ndarray  # (12, 12): host and target poses
    cross: np.ndarray  # (12, m): poses x depths
    depth_diag: np.ndarray  # (m,): the depth block is diagonal
    g_pose: np.ndarray  # (12,)
    g_depth: np.ndarray  # (m,)
    error: float  # sum of squared whitened residuals

    def factor(self, keys: tuple[int, int, int]) -> gtsam.HessianFactor:
        """As a HessianFactor on (host pose, target pose, host depths)."""
        p, c, g = self.pose, self.cross, self.g_pose
        return gtsam.HessianFactor(
            keys[0], keys[1], keys[2],
            p[:6, :6], p[:6, 6:], c[:6], g[:6],
            p[6:, 6:], c[6:], g[6:],
            np.diag(self.depth_diag), self.g_depth, self.error,
        )  # fmt: skip


def pair_quadratics(
    edges: Sequence[PairEdges],
    points: Sequence[tuple[np.ndarray, np.ndarray, np.ndarray]],
    chunk_edges: int = 16384,
) -> list[PairQuadratic]:
    """The quadratics of many edge batches, each at its (host pose, target pose, host depths),
    in a few vectorized passes (``chunk_edges`` edges at a time)."""
    if len(edges) != len(points):
        raise ValueError(f"{len(edges)} edge batches for {len(points)} linearization points")
    out: list[PairQuadratic] = []
    start = 0
    while start < len(edges):
        stop, total = start, 0
        while stop < len(edges) and (stop == start or total + len(edges[stop]) <= chunk_edges):
            total += len(edges[stop])
            stop += 1
        out.extend(_quadratics_chunk(edges[start:stop], points[start:stop]))
        start = stop
    return out


def _whitened_batches(
    edges: Sequence[PairEdges], points: Sequence[tuple[np.ndarray, np.ndarray, np.ndarray]]
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, list[np.ndarray]]:
    """Whitened residuals (n, 2) and Jacobians (n, 2, 12), (n, 2) of many edge batches, each at
    its (host pose, target pose, host depths), in one vectorized pass; with the batches' edge
    counts and depth vectors."""
    first = edges[0]
    settings = (first.fxy, first.huber, first.min_depth)
    if any((e.fxy, e.huber, e.min_depth) != settings for e in edges):
        raise ValueError("batched edges must share calibration, Huber threshold and min depth")
    counts = np.array([len(e) for e in edges])
    depths = [np.asarray(p[2], dtype=np.float64) for p in points]
    for e, vector in zip(edges, depths, strict=True):
        if e.slots.max() >= len(vector):
            raise ValueError(f"slot {e.slots.max()} outside a {len(vector)}-vector of depths")
    r_ji, t_ji = relative_motion(np.stack([p[0] for p in points]), np.stack([p[1] for p in points]))
    res, jp, jd, _ = _project(
        np.repeat(r_ji, counts, axis=0),
        np.repeat(t_ji, counts, axis=0),
        np.concatenate([v[e.slots] for e, v in zip(edges, depths, strict=True)]),
        first.fxy,
        np.concatenate([e.rays for e in edges]),
        True,
        np.concatenate([e.targets for e in edges]),
        first.min_depth,
    )
    assert jp is not None and jd is not None
    sqrt_w = [e.sqrt_w for e in edges]
    if any(w.ndim == 2 for w in sqrt_w):  # per-axis weights: give the scalar ones both axes
        sqrt_w = [w if w.ndim == 2 else np.repeat(w[:, None], 2, axis=1) for w in sqrt_w]
    res, jp, jd = _whiten(res, jp, jd, np.concatenate(sqrt_w), first.huber)
    assert jp is not None and jd is not None
    return res, jp, jd, counts, depths


def target_normal_equations(
    edges: Sequence[PairEdges],
    points: Sequence[tuple[np.ndarray, np.ndarray, np.ndarray]],
    groups: np.ndarray,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Gauss-Newton systems of target poses alone (hosts and depths held) of edge batches at
    their (host pose, target pose, host depths), summed over runs of batches that begin at
    batch ``groups`` (runs that share one target pose).

    Returns per run ``J^T J`` (g, 6, 6), ``J^T r`` (g, 6) and the squared whitened error (g,),
    for gtsam's right perturbation of the target pose.
    """
    res, jp, _, counts, _ = _whitened_batches(edges, points)
    bounds = np.concatenate(
        [np.concatenate([[0], np.cumsum(counts)])[np.asarray(groups)], [len(res)]]
    )
    rows = np.ascontiguousarray(jp[:, :, 6:12]).reshape(-1, 6)  # two rows per edge
    hessians = np.stack([rows[2 * a : 2 * b].T @ rows[2 * a : 2 * b] for a, b in pairwise(bounds)])
    gradients = np.add.reduceat(rows * res.reshape(-1, 1), 2 * bounds[:-1], axis=0)
    errors = np.add.reduceat(res[:, 0] ** 2 + res[:, 1] ** 2, bounds[:-1])
    return hessians, gradients, errors


def _quadratics_chunk(
    edges: Sequence[PairEdges], points: Sequence[tuple[np.ndarray, np.ndarray, np.ndarray]]
) -> list[PairQuadratic]:
    res, jp, jd, counts, depths = _whitened_batches(edges, points)
    starts = np.concatenate([[0], np.cumsum(counts)[:-1]])
    g_pose = -np.add.reduceat(jp[:, 0] * res[:, :1] + jp[:, 1] * res[:, 1:], starts, axis=0)
    cross_edges = jp[:, 0] * jd[:, :1] + jp[:, 1] * jd[:, 1:]
    g_depth_edges = -(jd[:, 0] * res[:, 0] + jd[:, 1] * res[:, 1])
    diag_edges = jd[:, 0] ** 2 + jd[:, 1] ** 2
    errors = np.add.reduceat(res[:, 0] ** 2 + res[:, 1] ** 2, starts)
    rows = jp.reshape(-1, 12)
    out = []
    for b, (e, vector) in enumerate(zip(edges, depths, strict=True)):
        part = slice(starts[b], starts[b] + counts[b])
        a = rows[2 * part.start : 2 * part.stop]
        m = len(vector)
        cross = np.zeros((12, m))
        cross[:, e.slots] = cross_edges[part].T
        g_depth = np.zeros(m)
        g_depth[e.slots] = g_depth_edges[part]
        diag = np.zeros(m)
        diag[e.slots] = diag_edges[part]
        out.append(PairQuadratic(a.T @ a, cross, diag, g_pose[b], g_depth, float(errors[b])))
    return out


def make_pair_factor(
    host_key: int,
    target_key: int,
    depth_key: int,
    edges: PairEdges,
) -> gtsam.CustomFactor:
    """One nonlinear factor for all n edges from host frame to target frame (error dim 2n).

    Keys are ``[host_key, target_key, depth_key]``: two Pose3 and the host's inverse-depth
    m-vector, of which the edges use ``edges.slots``. The noise model is unit; each edge's
    residual is scaled by ``sqrt(w)``. With ``huber > 0`` every edge whose weighted residual norm
    ``r`` exceeds ``huber`` is further scaled, residual and Jacobian, by ``sqrt(huber / r)``
    (IRLS, weight frozen at the linearization point), so it adds ``huber * r / 2`` instead of
    ``r**2 / 2`` to the error. Edges that fail the ``min_depth`` test (see
    reprojection_residuals) contribute nothing.
    """
    host_key, target_key, depth_key = int(host_key), int(target_key), int(depth_key)
    if len({host_key, target_key, depth_key}) != 3:
        raise ValueError("host, target and depth keys must differ")
    n = len(edges)
    rows = np.arange(2 * n)
    cols = np.repeat(edges.slots, 2)

    def error_fn(
        this: gtsam.CustomFactor,
        values: gtsam.Values,
        H: gtsam.JacobianVector | None,  # noqa: N803
    ) -> np.ndarray:
        depths = values.atVector(depth_key)
        res, jp, jd = edges.whitened(
            values.atPose3(host_key).matrix(),
            values.atPose3(target_key).matrix(),
            depths,
            jacobians=H is not None,
        )
        if H is None or jp is None or jd is None:
            return res.reshape(-1)
        jp = jp.reshape(2 * n, 12)
        j_depth = np.zeros((2 * n, len(depths)))
        j_depth[rows, cols] = jd.reshape(-1)
        H.clear()
        H.extend([jp[:, :6], jp[:, 6:], j_depth])
        return res.reshape(-1)

    return gtsam.CustomFactor(
        gtsam.noiseModel.Unit.Create(2 * n), [host_key, target_key, depth_key], error_fn
    )
