"""One factor graph of poses X(i) and per-frame patch inverse depths D(i), in factor batches:
the variables, batches and estimate both solvers share.

``ISAM2Backend`` (``mgslam.backend.isam2``) updates it incrementally (window batches replaced,
frozen batches kept); ``BatchBackend`` (``mgslam.backend.batch``) solves the same graph from
scratch with Levenberg-Marquardt (a reference). Edges enter as ``PairEdges`` measurements; each
backend chooses the factor form it solves.
"""

from __future__ import annotations

import re
import sys
from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass, field
from typing import Any

import gtsam
import numpy as np

from mgslam.factors.batches import BatchKind, BatchRegistry
from mgslam.factors.reprojection import PairEdges, make_pair_factor


def X(i: int) -> int:  # noqa: N802 - GTSAM's symbol naming
    """Key of the pose of frame ``i``."""
    return gtsam.symbol("x", int(i))


def D(i: int) -> int:  # noqa: N802
    """Key of the inverse-depth vector of the patches hosted by frame ``i``."""
    return gtsam.symbol("d", int(i))


def key_symbol(key: int) -> tuple[str, int]:
    """The kind (``"x"`` a pose, ``"d"`` a depth vector) and frame of a key."""
    symbol = gtsam.Symbol(key)
    return chr(symbol.chr()), symbol.index()


def solver_message(exc: BaseException) -> str:
    """gtsam's (multi-line) exception text as one line: its first paragraph."""
    paragraph = str(exc).strip().split("\n\n")[0]
    return " ".join(paragraph.split())


def named_key(message: str) -> int | None:
    """The variable a gtsam error message names (``(Symbol: d209)``), if any."""
    match = re.search(r"Symbol: ([a-z])(\d+)", message)
    return gtsam.symbol(match.group(1), int(match.group(2))) if match else None


def _warn(message: str) -> None:
    print(message, file=sys.stderr)


@dataclass
class UpdateStats:
    """What one backend update did."""

    seconds: float
    factors_added: int
    factors_removed: int
    relinearized: int = 0
    cliques: int = 0
    batches_relinearized: int = 0


@dataclass
class EdgeBatch:
    """A batch of reprojection edges and the estimate its factor was linearized at."""

    host: int
    target: int
    edges: PairEdges
    linear_point: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None


@dataclass
class GraphBackend:
    """State shared by both solvers: the batch registry and the current estimate."""

    relinearize_threshold: float = 0.01
    depth_relinearize_threshold: float = 0.01
    loop_relinearize_threshold: float = 0.01  # relative-pose change, after a loop closure
    relinearize_skip: int = 1
    registry: BatchRegistry = field(default_factory=BatchRegistry)
    estimate: gtsam.Values = field(default_factory=gtsam.Values)  # BatchBackend; iSAM2 per key
    history: list[UpdateStats] = field(default_factory=list)
    # solver failures the backend recovered from: update number, error, variables anchored
    recoveries: list[dict[str, Any]] = field(default_factory=list)
    warn: Callable[[str], None] = _warn

    def __post_init__(self) -> None:
        self._new_values = gtsam.Values()
        self.edge_batches: dict[str, EdgeBatch] = {}
        self._patch_host = np.zeros(0, dtype=np.int64)
        self._patch_slot = np.zeros(0, dtype=np.int64)
        self._new_poses: list[int] = []  # added since the last update
        self._keys: set[int] = set()

    # variables --------------------------------------------------------------------------------
    def add_pose(self, i: int, pose: np.ndarray) -> None:
        self._insert(X(i), gtsam.Pose3(np.asarray(pose, dtype=np.float64)))
        self._new_poses.append(int(i))

    def add_depths(self, host: int, patch_ids: np.ndarray, inv_depths: np.ndarray) -> None:
        """The inverse-depth vector of frame ``host``'s patches ``patch_ids`` (in slot order)."""
        ids = np.asarray(patch_ids, dtype=np.int64)
        values = np.asarray(inv_depths, dtype=np.float64).ravel()
        if len(ids) != len(values) or len(ids) == 0:
            raise ValueError(f"{len(ids)} patch ids for {len(values)} inverse depths")
        self._insert(D(host), values.copy())
        size = int(ids.max()) + 1
        if size > len(self._patch_host):
            grow = size - len(self._patch_host)
            self._patch_host = np.concatenate([self._patch_host, np.full(grow, -1)])
            self._patch_slot = np.concatenate([self._patch_slot, np.full(grow, -1)])
        self._patch_host[ids] = host
        self._patch_slot[ids] = np.arange(len(ids))

    def _insert(self, key: int, value: Any) -> None:
        if key in self._keys:
            raise ValueError(f"variable {gtsam.DefaultKeyFormatter(key)} exists already")
        self._keys.add(key)
        self._new_values.insert(key, value)

    def _current_pose(self, key: int) -> np.ndarray:
        """The estimate of pose ``key`` (or its initial value before the solver has it)."""
        values = self._new_values if self._new_values.exists(key) else self.estimate
        return values.atPose3(key).matrix()

    def _current_vector(self, key: int) -> np.ndarray:
        values = self._new_values if self._new_values.exists(key) else self.estimate
        return values.atVector(key)

    def pose(self, i: int) -> np.ndarray:
        return self._current_pose(X(i))

    def poses(self, ids: Iterable[int]) -> np.ndarray:
        stacked = [self.pose(i) for i in ids]
        return np.stack(stacked) if stacked else np.zeros((0, 4, 4))

    def host_depths(self, host: int) -> np.ndarray:
        """The inverse-depth vector of frame ``host``'s patches."""
        return self._current_vector(D(host))

    def slots(self, patch_ids: np.ndarray) -> np.ndarray:
        """Positions of patches in their host's inverse-depth vector."""
        return self._patch_slot[np.asarray(patch_ids, dtype=np.int64)]

    def depths(self, patch_ids: Iterable[int]) -> np.ndarray:
        """Inverse depths of patches, gathered from their hosts' vectors."""
        ids = np.fromiter(patch_ids, dtype=np.int64)
        out = np.empty(len(ids))
        hosts = self._patch_host[ids]
        for host in np.unique(hosts):
            sel = hosts == host
            out[sel] = self.host_depths(int(host))[self._patch_slot[ids[sel]]]
        return out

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
        self._factors_added(factors)

    def _factors_added(self, factors: list[gtsam.NonlinearFactor]) -> None:
        """Hook for solvers that track which variables nonlinear factors use."""

    def set_edges(
        self, kind: BatchKind, target: int, batches: Iterable[tuple[str, int, PairEdges]]
    ) -> None:
        """Add or replace batches ``(name, host, edges)`` of reprojection edges into ``target``."""
        named = [(name, EdgeBatch(host, target, edges)) for name, host, edges in batches]
        factors = self._edge_factors([batch for _, batch in named])
        for (name, batch), factor in zip(named, factors, strict=True):
            self.edge_batches[name] = batch
            self.set_batch(name, kind, [factor], {"host": batch.host, "target": target})

    def _edge_factors(self, batches: list[EdgeBatch]) -> list[gtsam.NonlinearFactor]:
        return [make_pair_factor(X(b.host), X(b.target), D(b.host), b.edges) for b in batches]

    def remeasure(self, name: str, edges: PairEdges) -> None:
        """Swap the measurements of edge batch ``name`` (frozen ones too) for ``edges``, measured
        anew at a corrected estimate (after a loop closure)."""
        old = self.edge_batches[name]
        batch = EdgeBatch(old.host, old.target, edges)
        self.edge_batches[name] = batch
        self.registry.relinearize(name, self._edge_factors([batch]))

    def freeze(self, names: Iterable[str]) -> None:
        """Freeze batches ``names``: they stay in the graph, no longer replaced."""
        for name in names:
            self.registry.freeze(name)

    def remove(self, name: str) -> None:
        self.registry.remove(name)
        self.edge_batches.pop(name, None)

    def update(self, extra_iterations: int = 0) -> UpdateStats:
        raise NotImplementedError

    def relinearize(self, kinds: Iterable[BatchKind] | None = None, rigid: bool = False) -> int:
        """Relinearize edge batches whose estimate moved (a no-op for nonlinear solvers)."""
        return 0

    def prefetch(self) -> None:
        """Make the next reads of most estimates cheap (a no-op where they are)."""

    def num_factors(self) -> int:
        return self.registry.num_factors()

    def num_variables(self) -> int:
        return len(self._keys)
