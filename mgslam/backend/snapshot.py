"""The factor-graph snapshot every run saves (``graph.npz``), read by the inspection tools.

Format version 1, one NumPy ``.npz`` archive:
- ``version`` (int), ``calib`` (fx, fy, cx, cy), ``image_size`` (width, height), ``huber``
- ``frames`` (F,) graph frame ids; ``poses`` (F, 4, 4) their camera-to-world estimates
- ``patch_host`` (M,), ``patch_centre`` (M, 2), ``patch_colour`` (M, 3), ``patch_inv_depth`` (M,)
- edges, one row each: ``edge_host``, ``edge_target``, ``edge_patch``, ``edge_flow`` (E, 2)
  flow targets, ``edge_weight`` confidences, ``edge_kind`` (0 window, 1 frozen, 2 loop)
"""

from __future__ import annotations

import os
import tempfile
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from factors.batches import BatchKind
from mgslam.errors import MgslamError

if TYPE_CHECKING:
    from mgslam.frontend.tracker import Tracker

SNAPSHOT_VERSION = 1
EDGE_KINDS = {BatchKind.WINDOW: 0, BatchKind.FROZEN: 1, BatchKind.LOOP: 2}


def snapshot_arrays(tracker: Tracker) -> dict[str, np.ndarray]:
    """The tracker's graph and the backend's estimate as named arrays."""
    graph, backend = tracker.graph, tracker.backend
    alive = np.isin(graph.host, np.asarray(graph.frames))
    patches = np.nonzero(alive)[0]
    rows: dict[str, list[Any]] = {
        k: [] for k in ("host", "target", "patch", "flow", "weight", "kind")
    }
    for edge_set in graph.edges.values():
        registry = backend.registry
        kind = EDGE_KINDS.get(registry[edge_set.name].kind, 1) if edge_set.name in registry else 1
        n = len(edge_set.patches)
        rows["host"].append(np.full(n, edge_set.host))
        rows["target"].append(np.full(n, edge_set.target))
        rows["patch"].append(edge_set.patches)
        rows["flow"].append(edge_set.targets)
        rows["weight"].append(edge_set.weights)
        rows["kind"].append(np.full(n, kind))

    def cat(name: str, shape: tuple[int, ...], dtype: Any) -> np.ndarray:
        return np.concatenate(rows[name]).astype(dtype) if rows[name] else np.zeros(shape, dtype)

    return {
        "version": np.array(SNAPSHOT_VERSION),
        "calib": tracker.calib,
        "image_size": np.array([tracker.intrinsics.width, tracker.intrinsics.height]),
        "huber": np.array(tracker.huber),
        "frames": np.asarray(graph.frames, dtype=np.int64),
        "poses": backend.poses(graph.frames),
        "patch_id": patches,
        "patch_host": graph.host[patches],
        "patch_centre": graph.centre[patches],
        "patch_colour": graph.colour[patches],
        "patch_inv_depth": backend.depths(patches),
        "edge_host": cat("host", (0,), np.int64),
        "edge_target": cat("target", (0,), np.int64),
        "edge_patch": cat("patch", (0,), np.int64),
        "edge_flow": cat("flow", (0, 2), np.float64),
        "edge_weight": cat("weight", (0,), np.float64),
        "edge_kind": cat("kind", (0,), np.int8),
    }


def save_snapshot(path: Path, tracker: Tracker) -> None:
    """Write the snapshot atomically."""
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".npz")
    os.close(fd)
    try:
        np.savez_compressed(tmp, **snapshot_arrays(tracker))
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)


def load_snapshot(path: Path) -> dict[str, np.ndarray]:
    """Read a snapshot, checking its version."""
    if not path.is_file():
        raise MgslamError("no factor-graph snapshot here (is this a run folder?)", path)
    try:
        with np.load(path) as data:
            arrays = {k: data[k] for k in data.files}
    except (OSError, ValueError) as exc:
        raise MgslamError(f"unreadable snapshot: {exc}", path) from None
    version = int(arrays.get("version", -1))
    if version != SNAPSHOT_VERSION:
        raise MgslamError(f"snapshot version {version}, this mgslam reads {SNAPSHOT_VERSION}", path)
    return arrays
