"""The factor-graph snapshot every run saves (``graph.npz``), read by the inspection tools.

Format version 2: one NumPy ``.npz`` archive of plain arrays (no pickled objects). Frame ids are
input frame indices; patch ids index the tracker's patch arrays; ``B`` is the number of factor
batches, and every ``*_batch`` column indexes the batch table. Variables are the poses ``X(f)``
and, per host frame ``h``, the vector ``D(h)`` of its patches' inverse depths (``patch_slot``
is a patch's position in it).

Camera and settings
- ``version`` () int 2; ``calib`` (4,) fx, fy, cx, cy; ``image_size`` (2,) width, height
- ``huber`` () the pair factors' Huber threshold (px, 0: none); ``solver`` () 'isam2' | 'batch'

Pose variables
- ``frames`` (F,) keyframes (the tracker graph's frames, oldest first); ``poses`` (F, 4, 4) their
  camera-to-world estimates; ``frame_timestamp`` (F,) seconds; ``frame_path`` (F,) str, the
  image file each came from ('' where the reader gave none)
- ``dropped_frames`` (R,), ``dropped_poses`` (R, 4, 4), ``dropped_timestamp`` (R,): frames that left
  the graph but whose pose variables factors still use (kept by their ``anchor{k}`` priors)

Inverse-depth variables (every patch the tracker created)
- ``patch_id``, ``patch_host``, ``patch_slot`` (M,); ``patch_centre`` (M, 2) px in the host image;
  ``patch_colour`` (M, 3) uint8 RGB; ``patch_inv_depth`` (M,); ``patch_alive`` (M,) host is a
  keyframe

Factor batches (the backend's registry, in creation order)
- ``batch_name`` (B,) str; ``batch_kind`` (B,) int8 code, see ``KIND_CODES`` (window 0, frozen 1,
  loop 2, prior 3); ``batch_host``, ``batch_target`` (B,) frames of pair batches (-1 otherwise)
- ``batch_factors`` (B,) factor count; ``batch_pending`` (B,) bool, factors not yet in the solver
- ``batch_error`` (B,) the batch's error at the values stored here, gtsam's convention (half the
  squared whitened norm): for pair batches that of the nonlinear reprojection factor of the
  backend's own edge measurements (the iSAM2 backend holds them linearized), for the others
  that of the backend's factors
- ``batch_unmodelled`` (B,) factors the arrays below do not describe (0 for every batch the
  tracker makes); rebuilding from the arrays reproduces ``batch_error`` where it is 0

Pair-factor measurements (window, frozen and loop batches; one row per patch-to-frame edge)
- ``edge_batch``, ``edge_host``, ``edge_target``, ``edge_patch`` (E,); ``edge_flow`` (E, 2) flow
  targets; ``edge_guess`` (E, 2) the reprojections the flow started from; ``edge_weight`` (E,)
  confidences; ``edge_kind`` (E,) the batch's kind code. A batch's edges make one
  ``mgslam.factors.make_pair_factor`` over ``PairEdges`` (patch slots and centres, ``calib``,
  ``huber``).

Prior factors (prior batches: 'gauge', depth priors 'p{frame}', anchors 'anchor{k}')
- ``prior_pose_batch``, ``prior_pose_frame`` (P,), ``prior_pose_mean`` (P, 4, 4),
  ``prior_pose_sigma`` (P, 6): ``gtsam.PriorFactorPose3``
- ``prior_depth_batch``, ``prior_depth_frame``, ``prior_depth_slot``, ``prior_depth_mean``,
  ``prior_depth_sigma`` (Q,): one row per element of a diagonal ``gtsam.PriorFactorVector`` on
  an inverse-depth vector ``D(frame)``
- ``prior_distance_batch`` (S,), ``prior_distance_frames`` (S, 2), ``prior_distance_value``,
  ``prior_distance_sigma`` (S,): ``mgslam.factors.gauge.make_distance_factor`` (the scale
  gauge); the distance is recovered from the factor's error at the stored values

Backend updates (``backend.history``, one row per update)
- ``update_seconds``, ``update_factors_added``, ``update_factors_removed``,
  ``update_relinearized`` (variables), ``update_cliques``, ``update_batches_relinearized`` (U,)
  (all but the first three are 0 for the batch solver)

Version 1 (per-patch depth variables, no priors, loops or update statistics) is not read.
"""

from __future__ import annotations

import os
import tempfile
import zipfile
from collections.abc import Iterable
from pathlib import Path
from typing import TYPE_CHECKING, Any, Protocol

import gtsam
import numpy as np

from mgslam.backend.isam2 import ISAM2Backend
from mgslam.backend.solvers import D, X, key_symbol
from mgslam.errors import MgslamError
from mgslam.factors.batches import BatchKind

if TYPE_CHECKING:
    from mgslam.backend.solvers import GraphBackend
    from mgslam.camera import Intrinsics


class SnapshotSource(Protocol):
    """What a snapshot is taken of: the frontend's tracker, as far as the backend reads it.

    ``graph`` is its patch graph (frames, patches, edge sets), ``records`` its frame records
    (frame, timestamp, path); the backend layer names no frontend type.
    """

    graph: Any
    backend: GraphBackend
    records: Any
    calib: Any
    intrinsics: Intrinsics
    huber: float


SNAPSHOT_VERSION = 2
KIND_CODES = {BatchKind.WINDOW: 0, BatchKind.FROZEN: 1, BatchKind.LOOP: 2, BatchKind.PRIOR: 3}
KIND_NAMES = {code: str(kind) for kind, code in KIND_CODES.items()}
EDGE_KINDS = {k: v for k, v in KIND_CODES.items() if k is not BatchKind.PRIOR}

_POSE, _DEPTH = "x", "d"

# the arrays load_snapshot requires, with their number of dimensions
REQUIRED = {
    "calib": 1,
    "image_size": 1,
    "huber": 0,
    "frames": 1,
    "poses": 3,
    "frame_timestamp": 1,
    "frame_path": 1,
    "dropped_frames": 1,
    "dropped_poses": 3,
    "patch_id": 1,
    "patch_host": 1,
    "patch_slot": 1,
    "patch_centre": 2,
    "patch_colour": 2,
    "patch_inv_depth": 1,
    "patch_alive": 1,
    "batch_name": 1,
    "batch_kind": 1,
    "batch_host": 1,
    "batch_target": 1,
    "batch_factors": 1,
    "batch_error": 1,
    "batch_unmodelled": 1,
    "edge_batch": 1,
    "edge_host": 1,
    "edge_target": 1,
    "edge_patch": 1,
    "edge_flow": 2,
    "edge_weight": 1,
    "prior_pose_batch": 1,
    "prior_pose_frame": 1,
    "prior_pose_mean": 3,
    "prior_pose_sigma": 2,
    "prior_depth_batch": 1,
    "prior_depth_frame": 1,
    "prior_depth_slot": 1,
    "prior_depth_mean": 1,
    "prior_depth_sigma": 1,
    "prior_distance_batch": 1,
    "prior_distance_frames": 2,
    "prior_distance_value": 1,
    "prior_distance_sigma": 1,
    "update_seconds": 1,
    "update_relinearized": 1,
    "update_cliques": 1,
}


def _stack(rows: list[Any], shape: tuple[int, ...], dtype: Any) -> np.ndarray:
    """Rows stacked into one array, or an empty one of ``shape`` (first dimension 0)."""
    if not rows:
        return np.zeros(shape, dtype=dtype)
    return np.asarray(rows, dtype=dtype).reshape((-1, *shape[1:]))


def _concat(parts: list[np.ndarray], shape: tuple[int, ...], dtype: Any) -> np.ndarray:
    if not parts:
        return np.zeros(shape, dtype=dtype)
    return np.concatenate([np.asarray(p).reshape((-1, *shape[1:])) for p in parts]).astype(dtype)


def _pose_frames(tracker: SnapshotSource) -> list[int]:
    """Graph frames first, then every other frame whose pose variable a factor uses."""
    frames = [int(f) for f in tracker.graph.frames]
    known = set(frames)
    extra: set[int] = set()
    for batch in tracker.backend.registry:
        for factor in batch.factors:
            for key in factor.keys():
                kind, index = key_symbol(key)
                if kind == _POSE and index not in known:
                    extra.add(index)
    return frames + sorted(extra)


def _values(backend: GraphBackend, frames: Iterable[int], hosts: Iterable[int]) -> gtsam.Values:
    """The backend's current value (solved or still pending) of the listed variables."""
    values = gtsam.Values()
    for f in frames:
        values.insert(X(f), gtsam.Pose3(backend.pose(f)))
    for h in hosts:
        values.insert(D(h), np.asarray(backend.host_depths(h), dtype=np.float64))
    return values


def _sigmas(factor: gtsam.NoiseModelFactor) -> np.ndarray:
    return np.asarray(factor.noiseModel().sigmas(), dtype=np.float64).ravel()


class _PriorRows:
    """Prior factors sorted into pose priors, depth-vector priors and camera-distance factors."""

    def __init__(self) -> None:
        self.pose: list[tuple[int, int, np.ndarray, np.ndarray]] = []
        self.depth: list[tuple[np.ndarray, ...]] = []
        self.distance: list[tuple[int, int, int, float, float]] = []

    def add(self, b: int, factor: gtsam.NonlinearFactor, values: gtsam.Values) -> bool:
        """Record ``factor`` of batch ``b``; False when it is of no kind described here."""
        keys = [key_symbol(k) for k in factor.keys()]
        try:
            if isinstance(factor, gtsam.PriorFactorPose3) and keys[0][0] == _POSE:
                sigma = _sigmas(factor)
                if sigma.shape != (6,):
                    return False
                self.pose.append((b, keys[0][1], factor.prior().matrix(), sigma))
                return True
            if isinstance(factor, gtsam.PriorFactorVector) and keys[0][0] == _DEPTH:
                mean, sigma, noise = np.ravel(factor.prior()), _sigmas(factor), factor.noiseModel()
                diagonal = isinstance(noise, gtsam.noiseModel.Diagonal)
                if (
                    mean.shape != sigma.shape
                    or not diagonal
                    or isinstance(noise, gtsam.noiseModel.Constrained)
                ):
                    return False  # only uncorrelated Gaussian priors split into rows
                n = len(mean)
                self.depth.append(
                    (np.full(n, b), np.full(n, keys[0][1]), np.arange(n), mean, sigma)
                )
                return True
            if (
                isinstance(factor, gtsam.CustomFactor)
                and len(keys) == 2
                and all(kind == _POSE for kind, _ in keys)
                and factor.dim() == 1
            ):
                # the scale gauge: its error |t_b - t_a| - distance gives back the distance
                ta = values.atPose3(factor.keys()[0]).translation()
                tb = values.atPose3(factor.keys()[1]).translation()
                err = float(np.ravel(factor.unwhitenedError(values))[0])
                distance = float(np.linalg.norm(tb - ta)) - err
                sigma = _sigmas(factor)
                self.distance.append((b, keys[0][1], keys[1][1], distance, float(sigma[0])))
                return True
        except (RuntimeError, AttributeError, TypeError, IndexError):
            return False
        return False

    def arrays(self) -> dict[str, np.ndarray]:
        pose, dist = self.pose, self.distance
        depth = [np.concatenate(col) for col in zip(*self.depth, strict=True)] or [
            np.zeros(0) for _ in range(5)
        ]
        return {
            "prior_pose_batch": _stack([r[0] for r in pose], (0,), np.int64),
            "prior_pose_frame": _stack([r[1] for r in pose], (0,), np.int64),
            "prior_pose_mean": _stack([r[2] for r in pose], (0, 4, 4), np.float64),
            "prior_pose_sigma": _stack([r[3] for r in pose], (0, 6), np.float64),
            "prior_depth_batch": depth[0].astype(np.int64),
            "prior_depth_frame": depth[1].astype(np.int64),
            "prior_depth_slot": depth[2].astype(np.int64),
            "prior_depth_mean": depth[3].astype(np.float64),
            "prior_depth_sigma": depth[4].astype(np.float64),
            "prior_distance_batch": _stack([r[0] for r in dist], (0,), np.int64),
            "prior_distance_frames": _stack([r[1:3] for r in dist], (0, 2), np.int64),
            "prior_distance_value": _stack([r[3] for r in dist], (0,), np.float64),
            "prior_distance_sigma": _stack([r[4] for r in dist], (0,), np.float64),
        }


def _edge_error(backend: GraphBackend, name: str) -> float | None:
    """Nonlinear error of the backend's own measurements of edge batch ``name`` (None: none)."""
    batch = getattr(backend, "edge_batches", {}).get(name)
    if batch is None:
        return None
    res, _, _ = batch.edges.whitened(
        backend.pose(batch.host),
        backend.pose(batch.target),
        backend.host_depths(batch.host),
        jacobians=False,
    )
    return 0.5 * float(np.sum(res * res))


def snapshot_arrays(tracker: SnapshotSource) -> dict[str, np.ndarray]:
    """The tracker's graph, the backend's factor batches and estimate as named arrays."""
    graph, backend = tracker.graph, tracker.backend
    registry = backend.registry
    frames = [int(f) for f in graph.frames]
    pose_frames = _pose_frames(tracker)
    dropped = pose_frames[len(frames) :]
    patches = np.arange(graph.num_patches, dtype=np.int64)
    hosts = np.unique(np.asarray(graph.host, dtype=np.int64))
    values = _values(backend, pose_frames, hosts)
    batches = list(registry)
    edges, modelled = _edge_arrays(graph, backend, batches)
    priors = _PriorRows()
    errors = np.zeros(len(batches))
    for b, batch in enumerate(batches):
        edge_error = _edge_error(backend, batch.name)
        if edge_error is not None:
            errors[b] = edge_error
            continue
        errors[b] = sum(float(f.error(values)) for f in batch.factors)
        if batch.kind is BatchKind.PRIOR:
            modelled[b] = sum(priors.add(b, f, values) for f in batch.factors)
    hosts_of, targets_of = _batch_ends(graph, batches)
    solver = "isam2" if isinstance(backend, ISAM2Backend) else type(backend).__name__
    solver = "batch" if solver == "BatchBackend" else solver
    stamp, image_path = _record_lookup(tracker)
    arrays = {
        "version": np.array(SNAPSHOT_VERSION),
        "calib": np.asarray(tracker.calib, dtype=np.float64),
        "image_size": np.array([tracker.intrinsics.width, tracker.intrinsics.height]),
        "huber": np.array(float(tracker.huber)),
        "solver": np.array(solver),
        "frames": np.asarray(frames, dtype=np.int64),
        "poses": backend.poses(frames),
        "frame_timestamp": np.array([stamp(f) for f in frames], dtype=np.float64),
        "frame_path": np.array([image_path(f) for f in frames], dtype=str),
        "dropped_frames": np.asarray(dropped, dtype=np.int64),
        "dropped_poses": backend.poses(dropped),
        "dropped_timestamp": np.array([stamp(f) for f in dropped], dtype=np.float64),
        "patch_id": patches,
        "patch_host": np.asarray(graph.host, dtype=np.int64),
        "patch_slot": np.asarray(backend.slots(patches), dtype=np.int64),
        "patch_centre": np.asarray(graph.centre, dtype=np.float64).reshape(-1, 2),
        "patch_colour": np.asarray(graph.colour, dtype=np.uint8).reshape(-1, 3),
        "patch_inv_depth": backend.depths(patches),
        "patch_alive": np.isin(graph.host, np.asarray(frames, dtype=np.int64)),
        "batch_name": np.array([b.name for b in batches], dtype=str),
        "batch_kind": np.array([KIND_CODES[b.kind] for b in batches], dtype=np.int8),
        "batch_host": np.asarray(hosts_of, dtype=np.int64),
        "batch_target": np.asarray(targets_of, dtype=np.int64),
        "batch_factors": np.array([len(b.factors) for b in batches], dtype=np.int64),
        "batch_pending": np.array([registry.is_pending(b.name) for b in batches], dtype=bool),
        "batch_error": errors,
        "batch_unmodelled": np.array([len(b.factors) for b in batches], dtype=np.int64) - modelled,
        **edges,
        **_update_arrays(backend.history),
    }
    arrays.update(priors.arrays())
    return arrays


def _record_lookup(tracker: SnapshotSource) -> tuple[Any, Any]:
    """Functions of a frame id: its timestamp (NaN if unknown) and image path ("" if none)."""
    records = {r.frame: r for r in tracker.records}

    def stamp(f: int) -> float:
        record = records.get(f)
        return float(record.timestamp) if record is not None else float("nan")

    def image_path(f: int) -> str:
        record = records.get(f)
        return str(record.path) if record is not None and record.path else ""

    return stamp, image_path


def _edge_arrays(
    graph: Any, backend: GraphBackend, batches: list[Any]
) -> tuple[dict[str, np.ndarray], np.ndarray]:
    """The ``edge_*`` arrays of every edge a backend factor holds, and per batch the factors
    those edges model (the whole batch where its edge set is)."""
    index = {b.name: i for i, b in enumerate(batches)}
    parts: dict[str, list[np.ndarray]] = {
        k: [] for k in ("batch", "host", "target", "patch", "flow", "guess", "weight", "kind")
    }
    modelled = np.zeros(len(batches), dtype=np.int64)
    edge_batches = getattr(backend, "edge_batches", {})
    for edge_set in graph.edges.values():
        b = index.get(edge_set.name)
        measured = edge_batches.get(edge_set.name)
        if b is None or measured is None or batches[b].kind is BatchKind.PRIOR:
            continue  # no factor of the backend holds these edges
        n = len(edge_set.patches)
        code = KIND_CODES[batches[b].kind]
        for key, value in (
            ("batch", np.full(n, b)),
            ("host", np.full(n, edge_set.host)),
            ("target", np.full(n, edge_set.target)),
            ("patch", edge_set.patches),
            ("flow", edge_set.targets),
            ("guess", edge_set.guesses),
            ("weight", edge_set.weights),
            ("kind", np.full(n, code)),
        ):
            parts[key].append(np.asarray(value))
        if len(measured.edges) == n:
            modelled[b] = len(batches[b].factors)  # the edge set is the whole batch
    shapes = {"flow": (0, 2), "guess": (0, 2)}
    dtypes = {"flow": np.float64, "guess": np.float64, "weight": np.float64, "kind": np.int8}
    arrays = {
        f"edge_{k}": _concat(v, shapes.get(k, (0,)), dtypes.get(k, np.int64))
        for k, v in parts.items()
    }
    return arrays, modelled


def _batch_ends(graph: Any, batches: list[Any]) -> tuple[list[int], list[int]]:
    """Each batch's host and target frame (its meta, else its edge set's, else -1)."""
    hosts_of, targets_of = [], []
    for batch in batches:
        edge_set = graph.edges.get(batch.name)
        host = batch.meta.get("host", edge_set.host if edge_set is not None else -1)
        target = batch.meta.get("target", edge_set.target if edge_set is not None else -1)
        hosts_of.append(int(host))
        targets_of.append(int(target))
    return hosts_of, targets_of


def _update_arrays(history: list[Any]) -> dict[str, np.ndarray]:
    """The ``update_*`` arrays: one row per backend update."""
    return {
        "update_seconds": np.array([s.seconds for s in history], dtype=np.float64),
        "update_factors_added": np.array([s.factors_added for s in history], dtype=np.int64),
        "update_factors_removed": np.array([s.factors_removed for s in history], dtype=np.int64),
        "update_relinearized": np.array([s.relinearized for s in history], dtype=np.int64),
        "update_cliques": np.array([s.cliques for s in history], dtype=np.int64),
        "update_batches_relinearized": np.array(
            [getattr(s, "batches_relinearized", 0) for s in history], dtype=np.int64
        ),
    }


def save_snapshot(path: Path, tracker: SnapshotSource) -> None:
    """Write the snapshot atomically."""
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".npz")
    os.close(fd)
    try:
        np.savez_compressed(tmp, **snapshot_arrays(tracker))
        umask = os.umask(0)
        os.umask(umask)
        os.chmod(tmp, 0o666 & ~umask)  # mkstemp makes 0600; outputs get the usual permissions
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)


def load_snapshot(path: Path) -> dict[str, np.ndarray]:
    """Read a snapshot, checking its version and that it holds every array of the format."""
    path = Path(path)
    if not path.is_file():
        raise MgslamError("no factor-graph snapshot here (is this a run folder?)", path)
    try:
        with np.load(path, allow_pickle=False) as data:
            arrays = {k: data[k] for k in data.files}
    except (OSError, ValueError, EOFError, zipfile.BadZipFile) as exc:
        raise MgslamError(f"unreadable snapshot: {exc}", path) from None
    try:
        version = int(arrays.get("version", -1))
    except (TypeError, ValueError):
        version = -1
    if version != SNAPSHOT_VERSION:
        raise MgslamError(
            f"snapshot version {version}, this mgslam reads {SNAPSHOT_VERSION} "
            "(track the sequence again to write a current one)",
            path,
        )
    bad = [k for k, ndim in REQUIRED.items() if k not in arrays or arrays[k].ndim != ndim]
    if bad:
        raise MgslamError(f"snapshot lacks or has malformed arrays: {', '.join(bad)}", path)
    return arrays
