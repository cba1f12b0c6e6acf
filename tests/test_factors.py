"""Tests of the weighted patch reprojection factors (factors/reprojection.py)."""

from __future__ import annotations

import gtsam
import numpy as np
import pytest

from mgslam.camera import Intrinsics
from mgslam.factors import (
    PairEdges,
    bearings,
    huber_weights,
    make_pair_factor,
    pair_quadratics,
    reprojection_residuals,
)

CALIB = (320.0, 300.0, 320.0, 240.0)
X = gtsam.symbol_shorthand.X
D = gtsam.symbol_shorthand.D


def random_pose(rng: np.random.Generator, rot: float = 0.1, trans: float = 0.3) -> gtsam.Pose3:
    return gtsam.Pose3(gtsam.Rot3.Expmap(rng.normal(size=3) * rot), rng.normal(size=3) * trans)


def edge_set(
    rng: np.random.Generator, n: int = 20
) -> tuple[gtsam.Pose3, gtsam.Pose3, np.ndarray, np.ndarray, np.ndarray]:
    """Host/target poses, host pixels, inverse depths and noisy targets of n edges."""
    t_host = random_pose(rng)
    t_target = t_host.compose(random_pose(rng, 0.05, 0.2))
    pixels = rng.uniform((40.0, 40.0), (600.0, 440.0), size=(n, 2))
    depths = rng.uniform(0.2, 1.0, size=n)
    exact = reprojection_residuals(t_host, t_target, depths, CALIB, pixels, np.zeros((n, 2)))[0]
    return t_host, t_target, pixels, depths, exact + rng.normal(size=(n, 2)) * 3.0


def direct_projection(
    t_host: gtsam.Pose3, t_target: gtsam.Pose3, depths: np.ndarray, pixels: np.ndarray
) -> np.ndarray:
    """Reference: back-project with depth 1/d, transform, project (no homogeneous trick)."""
    fx, fy, cx, cy = CALIB
    out = []
    for (u, v), d in zip(pixels, depths, strict=True):
        p_host = np.array([(u - cx) / fx, (v - cy) / fy, 1.0]) / d
        p_world = t_host.transformFrom(p_host)
        p_cam = t_target.transformTo(p_world)
        out.append([fx * p_cam[0] / p_cam[2] + cx, fy * p_cam[1] / p_cam[2] + cy])
    return np.array(out)


def numeric_jacobians(
    t_host: gtsam.Pose3,
    t_target: gtsam.Pose3,
    depths: np.ndarray,
    pixels: np.ndarray,
    targets: np.ndarray,
    eps: float = 1e-6,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    def res(th: gtsam.Pose3, tt: gtsam.Pose3, d: np.ndarray) -> np.ndarray:
        return reprojection_residuals(th, tt, d, CALIB, pixels, targets)[0]

    n = len(depths)
    j_host = np.zeros((n, 2, 6))
    j_target = np.zeros((n, 2, 6))
    for k in range(6):
        e = np.zeros(6)
        e[k] = eps
        j_host[:, :, k] = (
            res(t_host.retract(e), t_target, depths) - res(t_host.retract(-e), t_target, depths)
        ) / (2 * eps)
        j_target[:, :, k] = (
            res(t_host, t_target.retract(e), depths) - res(t_host, t_target.retract(-e), depths)
        ) / (2 * eps)
    j_depth = res(t_host, t_target, depths + eps) - res(t_host, t_target, depths - eps)
    j_depth /= 2 * eps
    return j_host, j_target, j_depth


def insert_values(
    values: gtsam.Values, poses: dict[int, gtsam.Pose3], depths: dict[int, np.ndarray]
) -> gtsam.Values:
    """Poses X(i) and the inverse-depth vectors D(host)."""
    for i, pose in poses.items():
        values.insert(X(i), pose)
    for host, d in depths.items():
        values.insert(D(host), np.asarray(d, dtype=np.float64))
    return values


def pair_values(t_host: gtsam.Pose3, t_target: gtsam.Pose3, depths: np.ndarray) -> gtsam.Values:
    return insert_values(gtsam.Values(), {0: t_host, 1: t_target}, {0: depths})


def pair_edges(
    pixels: np.ndarray, targets: np.ndarray, weights: np.ndarray, huber: float = 0.0
) -> PairEdges:
    return PairEdges(CALIB, np.arange(len(pixels)), pixels, targets, weights, huber=huber)


def pair_factor(
    pixels: np.ndarray, targets: np.ndarray, weights: np.ndarray, huber: float = 0.0
) -> gtsam.CustomFactor:
    return make_pair_factor(X(0), X(1), D(0), pair_edges(pixels, targets, weights, huber))


# -- reprojection_residuals -----------------------------------------------------------------


def test_residual_matches_direct_projection() -> None:
    rng = np.random.default_rng(0)
    t_host, t_target, pixels, depths, targets = edge_set(rng)
    res, _, _, _, valid = reprojection_residuals(t_host, t_target, depths, CALIB, pixels, targets)
    assert valid.all()
    np.testing.assert_allclose(
        res, direct_projection(t_host, t_target, depths, pixels) - targets, atol=1e-9
    )


@pytest.mark.parametrize("seed", [1, 2, 3])
def test_jacobians_match_central_differences(seed: int) -> None:
    rng = np.random.default_rng(seed)
    t_host, t_target, pixels, depths, targets = edge_set(rng, 30)
    _, j_host, j_target, j_depth, valid = reprojection_residuals(
        t_host, t_target, depths, CALIB, pixels, targets
    )
    assert valid.all()
    n_host, n_target, n_depth = numeric_jacobians(t_host, t_target, depths, pixels, targets)
    scale = np.abs(n_host).max()
    np.testing.assert_allclose(j_host, n_host, atol=1e-6 * scale)
    np.testing.assert_allclose(j_target, n_target, atol=1e-6 * scale)
    np.testing.assert_allclose(j_depth, n_depth, atol=1e-6 * np.abs(n_depth).max())


def test_pose_matrices_and_intrinsics_are_accepted() -> None:
    rng = np.random.default_rng(4)
    t_host, t_target, pixels, depths, targets = edge_set(rng)
    a = reprojection_residuals(t_host, t_target, depths, CALIB, pixels, targets)
    intr = Intrinsics(*CALIB, width=640, height=480)
    b = reprojection_residuals(t_host.matrix(), t_target.matrix(), depths, intr, pixels, targets)
    for x, y in zip(a, b, strict=True):
        np.testing.assert_allclose(x, y)


def test_zero_inverse_depth_is_a_point_at_infinity() -> None:
    rng = np.random.default_rng(5)
    t_host, t_target, pixels, _, targets = edge_set(rng, 10)
    zero = np.zeros(10)
    res, j_host, j_target, j_depth, valid = reprojection_residuals(
        t_host, t_target, zero, CALIB, pixels, targets
    )
    assert valid.all() and np.isfinite(res).all()
    # Only rotation matters at infinity: translations have no effect ...
    moved = gtsam.Pose3(t_target.rotation(), t_target.translation() + np.array([1.0, -2.0, 3.0]))
    res_moved = reprojection_residuals(t_host, moved, zero, CALIB, pixels, targets)[0]
    np.testing.assert_allclose(res, res_moved, atol=1e-9)
    np.testing.assert_allclose(j_host[:, :, 3:], 0.0, atol=1e-12)
    np.testing.assert_allclose(j_target[:, :, 3:], 0.0, atol=1e-12)
    # ... but the inverse depth does, and its derivative matches differences from d = 0.
    n_depth = numeric_jacobians(t_host, t_target, zero, pixels, targets)[2]
    np.testing.assert_allclose(j_depth, n_depth, atol=1e-5 * np.abs(n_depth).max())


def test_behind_target_camera_is_invalid_and_zero() -> None:
    rng = np.random.default_rng(6)
    t_host, t_target, pixels, depths, targets = edge_set(rng, 8)
    # Turn the target camera around: all patches are behind it.
    flipped = t_target.compose(gtsam.Pose3(gtsam.Rot3.Ry(np.pi), np.zeros(3)))
    res, j_host, j_target, j_depth, valid = reprojection_residuals(
        t_host, flipped, depths, CALIB, pixels, targets
    )
    assert not valid.any()
    for arr in (res, j_host, j_target, j_depth):
        assert np.all(arr == 0.0)


def test_non_finite_depth_is_invalid_and_zero() -> None:
    rng = np.random.default_rng(8)
    t_host, t_target, pixels, depths, targets = edge_set(rng, 4)
    depths[1] = np.nan
    depths[2] = np.inf
    res, j_host, j_target, j_depth, valid = reprojection_residuals(
        t_host, t_target, depths, CALIB, pixels, targets
    )
    assert valid.tolist() == [True, False, False, True]
    for arr in (res, j_host, j_target, j_depth):
        assert np.isfinite(arr).all() and np.all(arr[1:3] == 0.0) and np.any(arr[0] != 0.0)


def test_valid_mask_mixes_edges() -> None:
    # Target 1 m in front of the host, looking at it: near points are behind the target.
    t_host = gtsam.Pose3()
    t_target = gtsam.Pose3(gtsam.Rot3.Ry(np.pi), np.array([0.0, 0.0, 1.0]))
    pixels = np.array([[320.0, 240.0], [320.0, 240.0]])
    depths = np.array([1 / 0.5, 1 / 3.0])  # 0.5 m: between the cameras; 3 m: behind the target
    res, *_, valid = reprojection_residuals(t_host, t_target, depths, CALIB, pixels, pixels)
    assert valid.tolist() == [True, False]
    assert np.all(res[1] == 0.0)


def test_bad_shapes_raise() -> None:
    with pytest.raises(ValueError, match="edge counts"):
        reprojection_residuals(
            gtsam.Pose3(), gtsam.Pose3(), np.ones(3), CALIB, np.zeros((2, 2)), np.zeros((2, 2))
        )
    with pytest.raises(ValueError, match="calib"):
        reprojection_residuals(
            gtsam.Pose3(), gtsam.Pose3(), np.ones(2), (1.0, 2.0), np.zeros((2, 2)), np.zeros((2, 2))
        )
    with pytest.raises(ValueError, match="4x4"):
        reprojection_residuals(
            np.eye(3), gtsam.Pose3(), np.ones(2), CALIB, np.zeros((2, 2)), np.zeros((2, 2))
        )


def test_helpers() -> None:
    rays = bearings(CALIB, np.array([[320.0, 240.0], [640.0, 540.0]]))
    np.testing.assert_allclose(rays, [[0.0, 0.0, 1.0], [1.0, 1.0, 1.0]])
    np.testing.assert_allclose(huber_weights(np.array([0.5, 2.0, 8.0]), 2.0), [1.0, 1.0, 0.25])
    np.testing.assert_allclose(huber_weights(np.array([0.5, 8.0]), 0.0), [1.0, 1.0])


# -- make_pair_factor ----------------------------------------------------------------------


def numeric_factor_jacobian(
    factor: gtsam.CustomFactor, values: gtsam.Values, eps: float = 1e-6
) -> np.ndarray:
    """Central differences of the whitened error over each key's retract, in key order."""
    cols = []
    for key in factor.keys():
        is_pose = gtsam.Symbol(key).chr() == ord("x")
        for k in range(6 if is_pose else len(values.atVector(key))):
            errs = []
            for sign in (1.0, -1.0):
                shifted = gtsam.Values(values)
                if is_pose:
                    e = np.zeros(6)
                    e[k] = sign * eps
                    shifted.update(key, values.atPose3(key).retract(e))
                else:
                    v = values.atVector(key).copy()
                    v[k] += sign * eps
                    shifted.update(key, v)
                errs.append(factor.whitenedError(shifted))
            cols.append((errs[0] - errs[1]) / (2 * eps))
    return np.stack(cols, axis=1)


@pytest.mark.parametrize("seed", [10, 11])
def test_factor_linearization_matches_numeric(seed: int) -> None:
    rng = np.random.default_rng(seed)
    n = 12
    t_host, t_target, pixels, depths, targets = edge_set(rng, n)
    weights = rng.uniform(0.0, 2.0, size=n)
    factor = pair_factor(pixels, targets, weights)
    values = pair_values(t_host, t_target, depths)
    assert factor.dim() == 2 * n and list(factor.keys()) == [X(0), X(1), D(0)]
    lin = factor.linearize(values)
    a, b = lin.jacobian()
    assert a.shape == (2 * n, 12 + n)
    num = numeric_factor_jacobian(factor, values)
    np.testing.assert_allclose(a, num, atol=1e-6 * np.abs(num).max())
    np.testing.assert_allclose(b, -factor.whitenedError(values), atol=1e-12)
    # Depth blocks only touch their own edge's rows.
    mask = np.zeros((2 * n, n), dtype=bool)
    for m in range(n):
        mask[2 * m : 2 * m + 2, m] = True
    assert np.all(a[:, 12:][~mask] == 0.0)
    # The analytic Jacobians from reprojection_residuals, scaled by sqrt(w).
    _, j_host, j_target, j_depth, _ = reprojection_residuals(
        t_host, t_target, depths, CALIB, pixels, targets
    )
    sw = np.sqrt(weights)[:, None, None]
    np.testing.assert_allclose(a[:, :6], (j_host * sw).reshape(2 * n, 6), atol=1e-9)
    np.testing.assert_allclose(a[:, 6:12], (j_target * sw).reshape(2 * n, 6), atol=1e-9)
    np.testing.assert_allclose(a[:, 12:][mask], (j_depth * sw[:, :, 0]).ravel(), atol=1e-9)


def test_weights_scale_the_error() -> None:
    rng = np.random.default_rng(12)
    n = 10
    t_host, t_target, pixels, depths, targets = edge_set(rng, n)
    values = pair_values(t_host, t_target, depths)
    res = reprojection_residuals(t_host, t_target, depths, CALIB, pixels, targets)[0]
    weights = rng.uniform(0.0, 3.0, size=n)
    err = pair_factor(pixels, targets, weights).error(values)
    assert err == pytest.approx(0.5 * np.sum(weights * np.sum(res**2, axis=1)), rel=1e-12)
    err1 = pair_factor(pixels, targets, np.ones(n)).error(values)
    assert pair_factor(pixels, targets, np.full(n, 4.0)).error(values) == pytest.approx(4 * err1)
    assert pair_factor(pixels, targets, np.zeros(n)).error(values) == 0.0
    whitened = pair_factor(pixels, targets, weights).whitenedError(values).reshape(n, 2)
    np.testing.assert_allclose(whitened, res * np.sqrt(weights)[:, None], atol=1e-12)


def test_huber_downweights_outliers() -> None:
    rng = np.random.default_rng(13)
    n = 10
    t_host, t_target, pixels, depths, _ = edge_set(rng, n)
    exact = reprojection_residuals(t_host, t_target, depths, CALIB, pixels, np.zeros((n, 2)))[0]
    offsets = rng.normal(size=(n, 2)) * 0.3  # inliers: well below the threshold
    offsets[3] = (30.0, -40.0)  # outlier: 50 px
    targets = exact + offsets
    values = pair_values(t_host, t_target, depths)
    weights = np.full(n, 2.0)
    k = 2.0
    plain = pair_factor(pixels, targets, weights).whitenedError(values).reshape(n, 2)
    robust_factor = pair_factor(pixels, targets, weights, huber=k)
    robust = robust_factor.whitenedError(values).reshape(n, 2)
    inliers = np.arange(n) != 3
    np.testing.assert_allclose(robust[inliers], plain[inliers], atol=1e-12)
    r = np.linalg.norm(plain[3])
    assert r == pytest.approx(np.sqrt(2.0) * 50.0, rel=1e-6)
    np.testing.assert_allclose(robust[3], plain[3] * np.sqrt(k / r), atol=1e-12)
    # The outlier's error is k r / 2 instead of r^2 / 2; Jacobian rows are scaled alike.
    inlier_error = 0.5 * np.sum(plain[inliers] ** 2)
    assert robust_factor.error(values) == pytest.approx(inlier_error + 0.5 * k * r, rel=1e-9)
    a_plain = pair_factor(pixels, targets, weights).linearize(values).jacobian()[0]
    a_robust = robust_factor.linearize(values).jacobian()[0]
    np.testing.assert_allclose(a_robust[6:8], a_plain[6:8] * np.sqrt(k / r), atol=1e-9)
    np.testing.assert_allclose(a_robust[:6], a_plain[:6], atol=1e-12)


def test_invalid_edges_contribute_nothing() -> None:
    t_host = gtsam.Pose3()
    t_target = gtsam.Pose3(gtsam.Rot3.Ry(np.pi), np.array([0.0, 0.0, 1.0]))
    pixels = np.array([[300.0, 250.0], [330.0, 230.0]])
    depths = np.array([1 / 0.5, 1 / 3.0])  # the second point is behind the target camera
    targets = np.array([[100.0, 100.0], [500.0, 400.0]])
    factor = pair_factor(pixels, targets, np.ones(2))
    values = pair_values(t_host, t_target, depths)
    err = factor.whitenedError(values)
    assert np.all(err[2:] == 0.0) and np.all(err[:2] != 0.0)
    a = factor.linearize(values).jacobian()[0]
    assert np.all(a[2:] == 0.0) and np.any(a[:2] != 0.0)


def test_pair_edges_and_factor_reject_bad_input() -> None:
    px = np.zeros((2, 2))
    slots = np.arange(2)
    edges = PairEdges(CALIB, slots, px, px, np.ones(2))
    with pytest.raises(ValueError, match="differ"):
        make_pair_factor(X(0), X(0), D(0), edges)
    with pytest.raises(ValueError, match="unique"):
        PairEdges(CALIB, np.zeros(2), px, px, np.ones(2))
    with pytest.raises(ValueError, match="edge counts"):
        PairEdges(CALIB, slots, px, px, np.ones(3))
    with pytest.raises(ValueError, match=">= 0"):
        PairEdges(CALIB, slots, px, px, np.array([1.0, -1.0]))
    with pytest.raises(ValueError, match="finite"):
        PairEdges(CALIB, slots, px, np.full((2, 2), np.nan), np.ones(2))
    with pytest.raises(ValueError, match="at least one"):
        PairEdges(CALIB, slots[:0], px[:0], px[:0], np.ones(0))
    with pytest.raises(ValueError, match="outside"):
        edges.whitened(np.eye(4), np.eye(4), np.ones(1), jacobians=False)


@pytest.mark.parametrize("huber", [0.0, 1.5])
def test_hessian_equals_the_nonlinear_factors_linearization(huber: float) -> None:
    rng = np.random.default_rng(15)
    n, m = 9, 14
    t_host, t_target, pixels, depths, targets = edge_set(rng, n)
    slots = rng.permutation(m)[:n]  # a subset of the host's patches, in any order
    vector = rng.uniform(0.2, 1.0, size=m)
    vector[slots] = depths
    edges = PairEdges(CALIB, slots, pixels, targets, rng.uniform(0.1, 2.0, n), huber=huber)
    values = insert_values(gtsam.Values(), {0: t_host, 1: t_target}, {0: vector})
    expected = gtsam.HessianFactor(make_pair_factor(X(0), X(1), D(0), edges).linearize(values))
    got = edges.hessian((X(0), X(1), D(0)), t_host.matrix(), t_target.matrix(), vector)
    scale = np.abs(expected.information()).max()
    np.testing.assert_allclose(got.information(), expected.information(), atol=1e-9 * scale)
    np.testing.assert_allclose(got.linearTerm(), expected.linearTerm(), atol=1e-9 * scale)
    assert got.constantTerm() == pytest.approx(expected.constantTerm(), rel=1e-12)


def test_batched_quadratics_equal_one_at_a_time() -> None:
    """pair_quadratics over batches of different sizes and poses (split into several chunks)
    gives each batch's own quadratic."""
    rng = np.random.default_rng(16)
    edges, points = [], []
    for n in (5, 12, 1, 30):
        t_host, t_target, pixels, depths, targets = edge_set(rng, n)
        vector = rng.uniform(0.2, 1.0, size=n + 3)
        slots = rng.permutation(n + 3)[:n]
        vector[slots] = depths
        edges.append(PairEdges(CALIB, slots, pixels, targets, rng.uniform(0.1, 2.0, n), 1.5))
        points.append((t_host.matrix(), t_target.matrix(), vector))
    keys = (X(0), X(1), D(0))
    batched = pair_quadratics(edges, points, chunk_edges=20)
    for e, point, quadratic in zip(edges, points, batched, strict=True):
        single = e.hessian(keys, *point)
        got = quadratic.factor(keys)
        np.testing.assert_allclose(got.augmentedInformation(), single.augmentedInformation())
    with pytest.raises(ValueError, match="share"):
        other = PairEdges((1.0, 1.0, 0.0, 0.0), [0], [[1.0, 1.0]], [[1.0, 1.0]], [1.0], 1.5)
        pair_quadratics([edges[0], other], [points[0], points[0]])


def test_factor_keeps_its_own_copy_of_the_measurements() -> None:
    rng = np.random.default_rng(14)
    t_host, t_target, pixels, depths, targets = edge_set(rng, 5)
    weights = np.ones(5)
    factor = pair_factor(pixels, targets, weights)
    values = pair_values(t_host, t_target, depths)
    before = factor.error(values)
    targets += 100.0
    weights[:] = 0.0
    pixels += 10.0
    assert factor.error(values) == before


# -- small graphs with a known optimum -----------------------------------------------------


def synthetic_scene(
    rng: np.random.Generator, n_frames: int = 4, per_frame: int = 13
) -> tuple[list[gtsam.Pose3], dict[int, tuple[int, np.ndarray, float]]]:
    """Cameras on an arc looking at points 2-5 m away; patches k -> (host, pixel, inv depth)."""
    poses = []
    for i in range(n_frames):
        angle = 0.08 * i
        rot = gtsam.Rot3.Ry(-angle).compose(gtsam.Rot3.Expmap(rng.normal(size=3) * 0.01))
        centre = np.array([0.4 * i, 0.05 * rng.normal(), 0.1 * i])
        poses.append(gtsam.Pose3(rot, centre))
    patches = {}
    for i in range(n_frames):
        for j in range(per_frame):
            pixel = rng.uniform((100.0, 80.0), (540.0, 400.0))
            patches[i * per_frame + j] = (i, pixel, 1.0 / rng.uniform(2.0, 5.0))
    return poses, patches


def scene_factors(
    poses: list[gtsam.Pose3],
    patches: dict[int, tuple[int, np.ndarray, float]],
    pairs: list[tuple[int, int]],
) -> gtsam.NonlinearFactorGraph:
    graph = gtsam.NonlinearFactorGraph()
    for i, j in pairs:
        ks = [k for k, (host, _, _) in patches.items() if host == i]
        pixels = np.array([patches[k][1] for k in ks])
        depths = np.array([patches[k][2] for k in ks])
        zero = np.zeros_like(pixels)
        exact = reprojection_residuals(poses[i], poses[j], depths, CALIB, pixels, zero)
        assert exact[4].all()
        weights = rng_weights(len(ks), seed=i * 10 + j)
        slots = np.arange(len(ks))  # a host's patches in id order
        edges = PairEdges(CALIB, slots, pixels, exact[0], weights, 1.0)
        graph.add(make_pair_factor(X(i), X(j), D(i), edges))
    return graph


def rng_weights(n: int, seed: int) -> np.ndarray:
    return np.random.default_rng(seed).uniform(0.5, 2.0, size=n)


def gauge_priors(poses: list[gtsam.Pose3], patches: dict) -> gtsam.NonlinearFactorGraph:
    graph = gtsam.NonlinearFactorGraph()
    graph.add(gtsam.PriorFactorPose3(X(0), poses[0], gtsam.noiseModel.Isotropic.Sigma(6, 1e-6)))
    host_depths = np.array([d for host, _, d in patches.values() if host == 0])
    sigmas = np.full(len(host_depths), 1e6)
    sigmas[0] = 1e-6  # the scale gauge: one inverse depth of frame 0
    graph.add(gtsam.PriorFactorVector(D(0), host_depths, gtsam.noiseModel.Diagonal.Sigmas(sigmas)))
    return graph


def perturbed_values(
    rng: np.random.Generator,
    poses: list[gtsam.Pose3],
    patches: dict[int, tuple[int, np.ndarray, float]],
    frames: list[int],
) -> gtsam.Values:
    pose_init = {
        i: poses[i] if i == 0 else poses[i].retract(rng.normal(size=6) * 0.02) for i in frames
    }
    depth_init = {
        i: np.array([d for host, _, d in patches.values() if host == i])
        * (1.0 + 0.1 * rng.normal(size=sum(1 for h, _, _ in patches.values() if h == i)))
        for i in frames
    }
    return insert_values(gtsam.Values(), pose_init, depth_init)


def assert_recovers(
    estimate: gtsam.Values,
    poses: list[gtsam.Pose3],
    patches: dict[int, tuple[int, np.ndarray, float]],
    tol: float = 1e-6,
) -> None:
    for i, pose in enumerate(poses):
        delta = pose.localCoordinates(estimate.atPose3(X(i)))
        assert np.abs(delta).max() < tol, (i, delta)
    for i in range(len(poses)):
        truth = np.array([d for host, _, d in patches.values() if host == i])
        np.testing.assert_array_less(np.abs(estimate.atVector(D(i)) - truth), tol * truth)


def all_pairs(frames: list[int]) -> list[tuple[int, int]]:
    return [(i, j) for i in frames for j in frames if i != j]


def test_levenberg_marquardt_recovers_known_optimum() -> None:
    rng = np.random.default_rng(20)
    poses, patches = synthetic_scene(rng)
    graph = scene_factors(poses, patches, all_pairs(list(range(4))))
    graph.push_back(gauge_priors(poses, patches))
    initial = perturbed_values(rng, poses, patches, list(range(4)))
    assert graph.error(initial) > 1.0
    params = gtsam.LevenbergMarquardtParams()
    params.setRelativeErrorTol(1e-15)
    params.setAbsoluteErrorTol(1e-20)
    params.setMaxIterations(100)
    result = gtsam.LevenbergMarquardtOptimizer(graph, initial, params).optimize()
    assert graph.error(result) < 1e-12
    assert_recovers(result, poses, patches)


def test_isam2_recovers_known_optimum_in_two_updates() -> None:
    rng = np.random.default_rng(21)
    poses, patches = synthetic_scene(rng)
    params = gtsam.ISAM2Params()
    params.setRelinearizeThreshold(1e-6)
    params.relinearizeSkip = 1
    isam = gtsam.ISAM2(params)
    first = [0, 1, 2]
    graph = scene_factors(poses, patches, all_pairs(first))
    graph.push_back(gauge_priors(poses, patches))
    isam.update(graph, perturbed_values(rng, poses, patches, first))
    # Second update: frame 3 with its patches and all edges to and from it.
    new_pairs = [(i, 3) for i in first] + [(3, j) for j in first]
    new_values = perturbed_values(rng, poses, patches, [3])
    isam.update(scene_factors(poses, patches, new_pairs), new_values)
    for _ in range(15):  # ISAM2 takes one Gauss-Newton step per update
        isam.update()
    estimate = isam.calculateEstimate()
    assert isam.getFactorsUnsafe().error(estimate) < 1e-12
    assert_recovers(estimate, poses, patches)
