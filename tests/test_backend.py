"""The two solvers on one small graph with a known optimum, through the backend API."""

from __future__ import annotations

import gtsam
import numpy as np
import pytest

from mgslam.backend import make_backend
from mgslam.backend.solvers import D, X
from mgslam.factors import BatchKind, PairEdges, reprojection_residuals

CALIB = (320.0, 300.0, 320.0, 240.0)
FRAMES, PATCHES = 4, 15


def scene(rng: np.random.Generator):
    poses = [
        gtsam.Pose3(gtsam.Rot3.Ry(-0.08 * i), np.array([0.4 * i, 0.03 * rng.normal(), 0.1 * i]))
        for i in range(FRAMES)
    ]
    pixels = rng.uniform((100.0, 80.0), (540.0, 400.0), size=(FRAMES, PATCHES, 2))
    depths = 1.0 / rng.uniform(2.0, 5.0, size=(FRAMES, PATCHES))
    return poses, pixels, depths


def build(kind: str, seed: int = 0, noise: float = 0.02, **thresholds: float):
    rng = np.random.default_rng(seed)
    poses, pixels, depths = scene(rng)
    config = {
        "relinearize_threshold": 1e-6,
        "relinearize_skip": 1,
        "depth_relinearize_threshold": 1e-6,
        "loop_relinearize_threshold": 1e-6,
    }
    backend = make_backend(kind, config | thresholds)
    for i in range(FRAMES):
        noisy = poses[i] if i == 0 else poses[i].retract(rng.normal(size=6) * noise)
        backend.add_pose(i, noisy.matrix())
        ids = np.arange(i * PATCHES, (i + 1) * PATCHES)
        backend.add_depths(i, ids, depths[i] * (1.0 + 0.1 * rng.normal(size=PATCHES)))
    sigmas = np.full(PATCHES, 1e6)
    sigmas[0] = 1e-6
    gauge = [
        gtsam.PriorFactorPose3(X(0), poses[0], gtsam.noiseModel.Isotropic.Sigma(6, 1e-6)),
        gtsam.PriorFactorVector(D(0), depths[0], gtsam.noiseModel.Diagonal.Sigmas(sigmas)),
    ]
    backend.set_batch("gauge", BatchKind.PRIOR, gauge)
    for i in range(FRAMES):
        for j in range(FRAMES):
            if i == j:
                continue
            zero = np.zeros((PATCHES, 2))
            exact = reprojection_residuals(poses[i], poses[j], depths[i], CALIB, pixels[i], zero)
            edges = PairEdges(CALIB, np.arange(PATCHES), pixels[i], exact[0], np.ones(PATCHES))
            backend.set_edges(BatchKind.WINDOW, j, [(f"e{i}-{j}", i, edges)])
    return backend, poses, depths


@pytest.mark.parametrize("kind", ["isam2", "batch"])
def test_backend_recovers_the_optimum(kind: str) -> None:
    backend, poses, depths = build(kind)
    backend.update(extra_iterations=20)
    for i in range(FRAMES):
        delta = poses[i].localCoordinates(gtsam.Pose3(backend.pose(i)))
        assert np.abs(delta).max() < 1e-6, (i, delta)
        ids = np.arange(i * PATCHES, (i + 1) * PATCHES)
        np.testing.assert_allclose(backend.depths(ids), depths[i], rtol=1e-6)


def test_isam2_relinearizes_moved_batches_only() -> None:
    backend, _, _ = build("isam2")
    first = backend.update(extra_iterations=0)
    assert first.batches_relinearized == 0
    # the first solve moved every pose far past the threshold: every window batch is stale
    assert backend.relinearize([BatchKind.WINDOW]) == FRAMES * (FRAMES - 1)
    backend.update(extra_iterations=20)
    assert backend.relinearize() == 0  # converged: nothing moved since the last linearization
    backend.freeze(["e0-1"])
    assert backend.registry["e0-1"].kind is BatchKind.FROZEN
    assert backend.relinearize([BatchKind.FROZEN]) == 0


@pytest.mark.parametrize("threshold", [1e-6, 10.0])
def test_loop_relinearization_tests_relative_poses_against_its_own_threshold(
    threshold: float,
) -> None:
    backend, _, _ = build(
        "isam2", depth_relinearize_threshold=10.0, loop_relinearize_threshold=threshold
    )
    backend.update(extra_iterations=0)  # moves every pose and relative pose
    expected = FRAMES * (FRAMES - 1) if threshold < 1.0 else 0
    assert backend.relinearize(rigid=True) == expected


def test_isam2_eliminates_poses_oldest_first_and_the_newest_last() -> None:
    backend, poses, _ = build("isam2")
    backend.RECENT_POSES = 2
    backend.update()

    def groups(limit: int) -> list[int]:
        ordering = backend._ordering(limit)
        return [ordering.at(X(i)) for i in backend._poses]

    # group numbers stay below ``limit`` (CCOLAMD's bound); older poses share group 1
    assert groups(4) == [1, 2, 3, 3]
    assert groups(3) == [1, 1, 2, 2]
    backend.add_pose(FRAMES, poses[-1].matrix())
    assert groups(5) == [1, 2, 3, 4, 4]
    assert groups(3) == [1, 1, 1, 2, 2]
    backend.update()  # CCOLAMD accepts them
    assert np.all(np.isfinite(backend.pose(FRAMES)))


def test_isam2_holds_the_linearization_point_of_container_only_variables() -> None:
    backend, _, _ = build("isam2", noise=0.2)
    initial = [backend.pose(i) for i in range(FRAMES)]
    backend.update(extra_iterations=20)  # relinearize_skip 1: ISAM2 checks every update
    point = backend.isam.getLinearizationPoint()
    moved = [i for i in range(1, FRAMES) if not np.allclose(backend.pose(i), initial[i], atol=0.1)]
    assert moved  # far past ISAM2's threshold, yet held: only containers use these poses
    for i in moved:
        np.testing.assert_allclose(point.atPose3(X(i)).matrix(), initial[i], atol=1e-12)
    # a global relinearization (after a loop closure) lets ISAM2 relinearize them too
    backend.relinearize()
    backend.update()
    point = backend.isam.getLinearizationPoint()
    for i in moved:
        np.testing.assert_allclose(point.atPose3(X(i)).matrix(), backend.pose(i), atol=0.1)
