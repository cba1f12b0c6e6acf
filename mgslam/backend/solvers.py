"""One factor graph of poses X(i) and patch inverse depths D(k), organised in factor batches.

``ISAM2Backend`` updates it incrementally (window batches replaced, frozen batches kept);
``BatchBackend`` solves the same graph from scratch with Levenberg-Marquardt (a reference).
"""

from __future__ import annotations

import time
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field
from typing import Any

import gtsam
import numpy as np

from factors.batches import BatchKind, BatchRegistry
from mgslam.errors import MgslamError


def X(i: int) -> int:  # noqa: N802 - GTSAM's symbol naming
    """Key of the pose of frame ``i``."""
    return gtsam.symbol("x", int(i))


def D(k: int) -> int:  # noqa: N802
    """Key of the inverse depth of patch ``k``."""
    return gtsam.symbol("d", int(k))


@dataclass
class UpdateStats:
    """What one backend update did."""

    seconds: float
    factors_added: int
    factors_removed: int
    relinearized: int = 0
    cliques: int = 0


@dataclass
class GraphBackend:
    """State shared by both solvers: the batch registry and the current estimate."""

    relinearize_threshold: float = 0.01
    depth_relinearize_threshold: float = 0.01
    relinearize_skip: int = 1
    registry: BatchRegistry = field(default_factory=BatchRegistry)
    estimate: gtsam.Values = field(default_factory=gtsam.Values)
    history: list[UpdateStats] = field(default_factory=list)

    def __post_init__(self) -> None:
        self._new_values = gtsam.Values()

    # variables --------------------------------------------------------------------------------
    def add_pose(self, i: int, pose: np.ndarray) -> None:
        self._insert(X(i), gtsam.Pose3(np.asarray(pose, dtype=np.float64)))

    def add_depths(self, patch_ids: Iterable[int], inv_depths: Iterable[float]) -> None:
        for k, d in zip(patch_ids, inv_depths, strict=True):
            self._insert(D(k), np.array([float(d)]))

    def _insert(self, key: int, value: Any) -> None:
        if self.estimate.exists(key) or self._new_values.exists(key):
            raise ValueError(f"variable {gtsam.DefaultKeyFormatter(key)} exists already")
        self._new_values.insert(key, value)

    def _holder(self, key: int) -> gtsam.Values:
        """The Values holding ``key``: not yet added to the solver, or its estimate."""
        return self._new_values if self._new_values.exists(key) else self.estimate

    def pose(self, i: int) -> np.ndarray:
        key = X(i)
        return self._holder(key).atPose3(key).matrix()

    def poses(self, ids: Iterable[int]) -> np.ndarray:
        stacked = [self.pose(i) for i in ids]
        return np.stack(stacked) if stacked else np.zeros((0, 4, 4))

    def depths(self, patch_ids: Iterable[int]) -> np.ndarray:
        return np.asarray(
            [self._holder(D(k)).atVector(D(k))[0] for k in patch_ids], dtype=np.float64
        )

    # batches ----------------------------------------------------------------------------------
    def set_batch(
        self,
        name: str,
        kind: BatchKind,
        factors: list[gtsam.NonlinearFactor],
        meta: Mapping | None = None,
    ) -> None:
        """Add the batch ``name`` or replace its factors."""
        if name in self.registry:
            self.registry.replace(name, factors, meta=dict(meta or {}))
        else:
            self.registry.add(name, kind, factors, meta=dict(meta or {}))

    def freeze(self, name: str) -> None:
        self.registry.freeze(name)

    def remove(self, name: str) -> None:
        self.registry.remove(name)

    def update(self, extra_iterations: int = 0) -> UpdateStats:
        raise NotImplementedError

    def num_factors(self) -> int:
        return self.registry.num_factors()

    def num_variables(self) -> int:
        return self.estimate.size()


class ISAM2Backend(GraphBackend):
    """Incremental smoothing: only variables that new or replaced factors touch are relinearized."""

    def __post_init__(self) -> None:
        super().__post_init__()
        params = gtsam.ISAM2Params()
        thresholds = gtsam.ISAM2ThresholdMap()
        thresholds.insert(("x", np.full(6, self.relinearize_threshold)))
        thresholds.insert(("d", np.array([self.depth_relinearize_threshold])))
        params.setRelinearizeThreshold(thresholds)
        params.relinearizeSkip = self.relinearize_skip
        params.enableRelinearization = True
        self.isam = gtsam.ISAM2(params)

    def update(self, extra_iterations: int = 0) -> UpdateStats:
        start = time.perf_counter()
        new_factors, remove = self.registry.pending()
        added = new_factors.size()
        try:
            result = self.isam.update(new_factors, self._new_values, remove)
            self.registry.commit(list(result.getNewFactorsIndices()))
            relinearized = result.getVariablesRelinearized()
            cliques = result.getCliques()
            for _ in range(extra_iterations):
                result = self.isam.update()
                relinearized += result.getVariablesRelinearized()
        except RuntimeError as exc:  # gtsam raises IndeterminantLinearSystem and others
            raise MgslamError(f"iSAM2 update failed: {exc}") from None
        self._new_values = gtsam.Values()
        self.estimate = self.isam.calculateEstimate()
        stats = UpdateStats(time.perf_counter() - start, added, len(remove), relinearized, cliques)
        self.history.append(stats)
        return stats


class BatchBackend(GraphBackend):
    """The whole graph re-solved by Levenberg-Marquardt from the current estimate each update."""

    max_iterations: int = 20

    def update(self, extra_iterations: int = 0) -> UpdateStats:
        start = time.perf_counter()
        new_factors, remove = self.registry.pending()
        added = new_factors.size()
        first = getattr(self, "_next_slot", 0)
        self._next_slot = first + added
        self.registry.commit(list(range(first, first + added)))  # slots only keep the books
        values = gtsam.Values(self.estimate)
        values.insert(self._new_values)
        self._new_values = gtsam.Values()
        params = gtsam.LevenbergMarquardtParams()
        params.setMaxIterations(self.max_iterations)
        params.setRelativeErrorTol(1e-6)
        params.setAbsoluteErrorTol(1e-9)
        try:
            self.estimate = gtsam.LevenbergMarquardtOptimizer(
                self.registry.graph(), values, params
            ).optimize()
        except RuntimeError as exc:
            raise MgslamError(f"Levenberg-Marquardt failed: {exc}") from None
        stats = UpdateStats(time.perf_counter() - start, added, len(remove))
        self.history.append(stats)
        return stats


def make_backend(kind: str, config: Mapping) -> GraphBackend:
    """The backend named ``kind`` ('isam2' or 'batch') configured from the backend section."""
    options = dict(
        relinearize_threshold=config["relinearize_threshold"],
        relinearize_skip=config["relinearize_skip"],
        depth_relinearize_threshold=config["depth_relinearize_threshold"],
    )
    if kind == "isam2":
        return ISAM2Backend(**options)
    if kind == "batch":
        return BatchBackend(**options)
    raise MgslamError(f"unknown backend {kind!r} (known: isam2, batch)")
