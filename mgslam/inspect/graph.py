"""A typed view of a loaded ``graph.npz`` snapshot (see mgslam.backend.snapshot for the format)."""

from __future__ import annotations

import sys
from pathlib import Path

import cv2
import gtsam
import numpy as np

from mgslam.backend.snapshot import KIND_NAMES, load_snapshot
from mgslam.backend.solvers import D, X
from mgslam.errors import MgslamError
from mgslam.factors.reprojection import bearings

SNAPSHOT_NAME = "graph.npz"
BATCH_KINDS = ("window", "frozen", "loop", "prior")


def snapshot_path(run: str | Path) -> Path:
    """The snapshot of a run folder, or ``run`` itself when it names a ``.npz`` file."""
    run = Path(run)
    if run.suffix == ".npz" and not run.is_dir():
        return run
    if not run.exists():
        raise MgslamError("no such run folder", run)
    return run / SNAPSHOT_NAME


class GraphSnapshot:
    """The arrays of one snapshot with the look-ups the tools share."""

    def __init__(self, arrays: dict[str, np.ndarray], path: Path | None = None):
        self.arrays = arrays
        self.path = path
        a = arrays
        self.calib = np.asarray(a["calib"], dtype=np.float64)
        self.width, self.height = (int(v) for v in a["image_size"])
        self.huber = float(a["huber"])
        self.solver = str(a["solver"]) if "solver" in a else "isam2"
        self.frames = np.asarray(a["frames"], dtype=np.int64)
        self.poses = np.asarray(a["poses"], dtype=np.float64).reshape(-1, 4, 4)
        self.timestamps = np.asarray(a["frame_timestamp"], dtype=np.float64)
        self.paths = [str(p) for p in a["frame_path"]]
        self.dropped_frames = np.asarray(a["dropped_frames"], dtype=np.int64)
        self.dropped_poses = np.asarray(a["dropped_poses"], dtype=np.float64).reshape(-1, 4, 4)
        self.patch_id = np.asarray(a["patch_id"], dtype=np.int64)
        self.patch_host = np.asarray(a["patch_host"], dtype=np.int64)
        self.patch_slot = np.asarray(a["patch_slot"], dtype=np.int64)
        self.patch_centre = np.asarray(a["patch_centre"], dtype=np.float64).reshape(-1, 2)
        self.patch_colour = np.asarray(a["patch_colour"], dtype=np.uint8).reshape(-1, 3)
        self.patch_inv_depth = np.asarray(a["patch_inv_depth"], dtype=np.float64)
        self.patch_alive = np.asarray(a["patch_alive"], dtype=bool)
        self.batch_name = [str(n) for n in a["batch_name"]]
        self.batch_kind = np.array([KIND_NAMES.get(int(c), "?") for c in a["batch_kind"]])
        self.batch_host = np.asarray(a["batch_host"], dtype=np.int64)
        self.batch_target = np.asarray(a["batch_target"], dtype=np.int64)
        self.batch_factors = np.asarray(a["batch_factors"], dtype=np.int64)
        self.batch_error = np.asarray(a["batch_error"], dtype=np.float64)
        self.batch_unmodelled = np.asarray(a["batch_unmodelled"], dtype=np.int64)
        self.edge_batch = np.asarray(a["edge_batch"], dtype=np.int64)
        self.edge_host = np.asarray(a["edge_host"], dtype=np.int64)
        self.edge_target = np.asarray(a["edge_target"], dtype=np.int64)
        self.edge_patch = np.asarray(a["edge_patch"], dtype=np.int64)
        self.edge_flow = np.asarray(a["edge_flow"], dtype=np.float64).reshape(-1, 2)
        self.edge_weight = np.asarray(a["edge_weight"], dtype=np.float64)
        self._check()
        self._pose = {int(f): p for f, p in zip(self.frames, self.poses, strict=True)}
        self._pose.update(
            {int(f): p for f, p in zip(self.dropped_frames, self.dropped_poses, strict=True)}
        )
        self._row = {int(f): i for i, f in enumerate(self.frames)}
        self._patch_order = np.argsort(self.patch_id, kind="stable")

    @classmethod
    def load(cls, run: str | Path) -> GraphSnapshot:
        """The snapshot of run folder ``run`` (or of the ``.npz`` file ``run``)."""
        path = snapshot_path(run)
        return cls(load_snapshot(path), path)

    def _check(self) -> None:
        """Cross-references between the arrays hold (MgslamError naming the file if not)."""
        problems = []
        if len(self.poses) != len(self.frames) or len(self.timestamps) != len(self.frames):
            problems.append("keyframe arrays differ in length")
        if len(self.paths) != len(self.frames):
            problems.append("keyframe paths differ in length")
        m = len(self.patch_id)
        for name in ("patch_host", "patch_slot", "patch_centre", "patch_colour", "patch_inv_depth"):
            if len(self.arrays[name]) != m:
                problems.append(f"{name} differs in length from patch_id")
        b = len(self.batch_name)
        for name in ("batch_kind", "batch_host", "batch_target", "batch_error", "batch_factors"):
            if len(self.arrays[name]) != b:
                problems.append(f"{name} differs in length from batch_name")
        e = len(self.edge_batch)
        for name in ("edge_host", "edge_target", "edge_patch", "edge_flow", "edge_weight"):
            if len(self.arrays[name]) != e:
                problems.append(f"{name} differs in length from edge_batch")
        if e and (self.edge_batch.min() < 0 or self.edge_batch.max() >= b):
            problems.append("edge_batch points outside the batch table")
        if e and not np.isin(self.edge_patch, self.patch_id).all():
            problems.append("edges name unknown patches")
        if problems:
            raise MgslamError("inconsistent snapshot: " + "; ".join(problems), self.path)

    # look-ups ---------------------------------------------------------------------------------
    @property
    def num_batches(self) -> int:
        return len(self.batch_name)

    @property
    def num_edges(self) -> int:
        return len(self.edge_batch)

    def pose(self, frame: int) -> np.ndarray:
        """Camera-to-world estimate of ``frame`` (a keyframe or a dropped, anchored frame)."""
        try:
            return self._pose[int(frame)]
        except KeyError:
            raise MgslamError(f"frame {frame} has no pose in the snapshot", self.path) from None

    def has_pose(self, frame: int) -> bool:
        return int(frame) in self._pose

    def keyframe_row(self, frame: int) -> int:
        """Row of keyframe ``frame`` in ``frames``; MgslamError listing the keyframes if absent."""
        row = self._row.get(int(frame))
        if row is None:
            raise MgslamError(
                f"frame {frame} is not a keyframe of this run (keyframes: "
                f"{describe_frames(self.frames)})",
                self.path,
            )
        return row

    def patch_rows(self, ids: np.ndarray) -> np.ndarray:
        """Rows of the patch arrays holding patches ``ids``."""
        ids = np.asarray(ids, dtype=np.int64)
        pos = np.searchsorted(self.patch_id[self._patch_order], ids)
        return self._patch_order[np.clip(pos, 0, max(len(self.patch_id) - 1, 0))]

    def batch_edges(self, b: int) -> np.ndarray:
        """Edge rows of batch ``b``."""
        return np.nonzero(self.edge_batch == b)[0]

    def world_points(self, rows: np.ndarray | None = None) -> np.ndarray:
        """World positions (n, 3) of the patches at ``rows`` (default all); inf where d <= 0."""
        rows = np.arange(len(self.patch_id)) if rows is None else np.asarray(rows)
        out = np.full((len(rows), 3), np.inf)
        if len(rows) == 0:
            return out
        d = self.patch_inv_depth[rows]
        ok = (d > 0) & np.array([self.has_pose(h) for h in self.patch_host[rows]], dtype=bool)
        if not ok.any():
            return out
        cam = bearings(self.calib, self.patch_centre[rows][ok]) / d[ok, None]
        poses = np.stack([self.pose(h) for h in self.patch_host[rows][ok]])
        out[ok] = np.einsum("nij,nj->ni", poses[:, :3, :3], cam) + poses[:, :3, 3]
        return out

    def observed_patches(self) -> np.ndarray:
        """Rows of the patches of keyframes that at least one edge observes."""
        seen = np.zeros(len(self.patch_id), dtype=bool)
        seen[self.patch_rows(self.edge_patch)] = True
        return np.nonzero(seen & self.patch_alive)[0]

    def host_depths(self) -> dict[int, np.ndarray]:
        """Each host frame's inverse-depth vector, its patches at their slots."""
        out: dict[int, np.ndarray] = {}
        for host in np.unique(self.patch_host):
            rows = np.nonzero(self.patch_host == host)[0]
            vector = np.zeros(int(self.patch_slot[rows].max()) + 1)
            vector[self.patch_slot[rows]] = self.patch_inv_depth[rows]
            out[int(host)] = vector
        return out

    def values(self) -> gtsam.Values:
        """Every stored variable as gtsam Values (keys X(frame), D(host frame))."""
        values = gtsam.Values()
        for f, pose in self._pose.items():
            values.insert(X(f), gtsam.Pose3(pose))
        for host, vector in self.host_depths().items():
            values.insert(D(host), vector)
        return values

    def image(self, frame: int) -> tuple[np.ndarray, str | None]:
        """Keyframe ``frame``'s image (RGB, resized to the tracked size) and a note if missing.

        A missing or unreadable image gives a mid-grey canvas and a one-line note.
        """
        path = self.paths[self.keyframe_row(frame)]
        blank = np.full((self.height, self.width, 3), 128, dtype=np.uint8)
        if not path:
            return blank, f"keyframe {frame} has no recorded image path"
        raw = cv2.imread(path, cv2.IMREAD_COLOR) if Path(path).is_file() else None
        if raw is None:
            return blank, f"image of keyframe {frame} is missing or unreadable: {path}"
        if raw.shape[:2] != (self.height, self.width):
            interp = cv2.INTER_AREA if raw.shape[1] > self.width else cv2.INTER_LINEAR
            raw = cv2.resize(raw, (self.width, self.height), interpolation=interp)
        return np.ascontiguousarray(raw[:, :, ::-1]), None


def describe_frames(frames: np.ndarray, limit: int = 12) -> str:
    """A short text of frame ids: all of them, or the first and last few."""
    ids = [int(f) for f in frames]
    if not ids:
        return "none"
    if len(ids) <= limit:
        return " ".join(map(str, ids))
    half = limit // 2
    return " ".join(map(str, ids[:half])) + " ... " + " ".join(map(str, ids[-half:]))


def note(message: str) -> None:
    """A one-line note to stderr."""
    print(f"note: {message}", file=sys.stderr)
