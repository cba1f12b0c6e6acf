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
from typing import Protocol

import gtsam
import numpy as np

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


_SKEW_FLAT = np.array([1, 2, 3, 5, 6, 7])  # off-diagonal entries of a row-major 3x3
_SKEW_SRC = np.array([2, 1, 2, 0, 1, 0])
_SKEW_SIGN = np.array([-1.0, 1.0, 1.0, -1.0, -1.0, 1.0])


def skew(v: np.ndarray) -> np.ndarray:
    """Cross-product matrices (n, 3, 3) of vectors (n, 3): ``skew(a) @ b == cross(a, b)``."""
    out = np.zeros((v.shape[0], 9))
    out[:, _SKEW_FLAT] = v[:, _SKEW_SRC] * _SKEW_SIGN
    return out.reshape(-1, 3, 3)


def _project(
    m_host: np.ndarray,
    m_target: np.ndarray,
    inv_depths: np.ndarray,
    fxy: tuple[float, float, float, float],
    rays: np.ndarray,
    neg_skew_rays: np.ndarray | None,
    targets: np.ndarray,
    min_depth: float,
) -> tuple[np.ndarray, np.ndarray | None, np.ndarray | None, np.ndarray]:
    """Core vectorized pass on 4x4 pose matrices and precomputed rays.

    Returns ``(residual (n, 2), J_pose (n, 2, 12) = [J_host | J_target], J_depth (n, 2),
    valid)``; the Jacobians are computed only when ``neg_skew_rays`` (``-skew(rays)``) is given.
    """
    fx, fy, cx, cy = fxy
    r_i, t_i = m_host[:3, :3], m_host[:3, 3]
    r_j, t_j = m_target[:3, :3], m_target[:3, 3]
    r_ji = r_j.T @ r_i
    t_ji = r_j.T @ (t_i - t_j)
    d = inv_depths
    q = rays @ r_ji.T + d[:, None] * t_ji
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
    if neg_skew_rays is None:
        return res, None, None, valid
    # d proj / d q; its rows are f iz (1, 0, -x) and f iz (0, 1, -y); zero on invalid edges.
    fiz = iz[:, None] * (fx, fy)
    dp = np.zeros((q.shape[0], 2, 3))
    dp[:, 0, 0] = fiz[:, 0]
    dp[:, 1, 1] = fiz[:, 1]
    dp[:, :, 2] = -fiz * xy
    a = dp @ r_ji
    j_pose = np.empty((q.shape[0], 2, 12))
    # Host, T_wi Exp(omega, v): dq = R_ji (omega x b + d v).
    j_pose[:, :, 0:3] = a @ neg_skew_rays
    j_pose[:, :, 3:6] = a * d[:, None, None]
    # Target, T_wj Exp(omega, v): dq = q x omega - d v.
    j_pose[:, :, 6:9] = dp @ skew(q)
    j_pose[:, :, 9:12] = dp * -d[:, None, None]
    j_depth = dp @ t_ji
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
        m_host, m_target, d, calib_tuple(calib), rays, -skew(rays), tg, min_depth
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
    host frame); ``weights`` are the flow confidences. The object keeps its own copies.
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
        w = np.asarray(weights, dtype=np.float64).ravel()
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
        self.neg_skew = -skew(self.rays)

    def __len__(self) -> int:
        return len(self.slots)

    def whitened(
        self, m_host: np.ndarray, m_target: np.ndarray, depths: np.ndarray, jacobians: bool
    ) -> tuple[np.ndarray, np.ndarray | None, np.ndarray | None]:
        """Weighted (and Huber-scaled) residuals (n, 2) and Jacobians (n, 2, 12), (n, 2)."""
        if self.slots.max() >= len(depths):
            raise ValueError(f"slot {self.slots.max()} outside a {len(depths)}-vector of depths")
        res, jp, jd, _ = _project(
            m_host,
            m_target,
            np.asarray(depths, dtype=np.float64)[self.slots],
            self.fxy,
            self.rays,
            self.neg_skew if jacobians else None,
            self.targets,
            self.min_depth,
        )
        scale = self.sqrt_w
        if self.huber > 0:
            norms = scale * np.hypot(res[:, 0], res[:, 1])
            scale = scale * np.sqrt(huber_weights(norms, self.huber))
        res *= scale[:, None]
        if jp is not None and jd is not None:
            jp *= scale[:, None, None]
            jd *= scale[:, None]
        return res, jp, jd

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
        res, jp, jd = self.whitened(m_host, m_target, depths, jacobians=True)
        assert jp is not None and jd is not None
        m = len(depths)
        a = jp.reshape(-1, 12)  # rows of all edges
        pose = a.T @ a
        cross = np.zeros((12, m))
        cross[:, self.slots] = (jp * jd[:, :, None]).sum(axis=1).T
        g_pose = -(a.T @ res.reshape(-1))
        g_depth = np.zeros(m)
        g_depth[self.slots] = -(jd * res).sum(axis=1)
        diag = np.zeros(m)
        diag[self.slots] = (jd * jd).sum(axis=1)
        return gtsam.HessianFactor(
            keys[0],
            keys[1],
            keys[2],
            pose[:6, :6],
            pose[:6, 6:],
            cross[:6],
            g_pose[:6],
            pose[6:, 6:],
            cross[6:],
            g_pose[6:],
            np.diag(diag),
            g_depth,
            float(np.sum(res * res)),
        )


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
