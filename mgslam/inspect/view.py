"""Interactive view in rerun (the optional ``view`` extra): after a run, or live during one.

``log_snapshot`` sends a run's keyframes (camera frusta and images), trajectory, patch points
and loop edges to a rerun recording; ``LiveView`` is a tracker keyframe listener that logs the
same while tracking (``tracker.keyframe_listeners.append(LiveView(...))``).
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

import numpy as np

from mgslam.errors import MgslamError
from mgslam.factors.batches import BatchKind
from mgslam.factors.reprojection import bearings

if TYPE_CHECKING:
    from mgslam.frontend.tracker import Keyframe, Tracker
    from mgslam.inspect.graph import GraphSnapshot

INSTALL_HINT = "rerun-sdk is not installed; install the viewer with: pip install 'mgslam[view]'"


def import_rerun() -> Any:
    """The rerun module; MgslamError saying in one line how to install it when absent."""
    try:
        import rerun
    except ImportError:
        raise MgslamError(INSTALL_HINT) from None
    return rerun


def _log_camera(
    rr: Any,
    rec: Any,
    path: str,
    pose: np.ndarray,
    calib: np.ndarray,
    size: tuple[int, int],
    image: np.ndarray | None,
) -> None:
    rec.log(path, rr.Transform3D(translation=pose[:3, 3], mat3x3=pose[:3, :3]))
    rec.log(
        path,
        rr.Pinhole(
            focal_length=[float(calib[0]), float(calib[1])],
            principal_point=[float(calib[2]), float(calib[3])],
            resolution=[size[0], size[1]],
            camera_xyz=rr.ViewCoordinates.RDF,
            image_plane_distance=0.2,
        ),
    )
    if image is not None:
        rec.log(f"{path}/image", rr.Image(image))


def log_snapshot(snap: GraphSnapshot, rec: Any, images: bool = True) -> None:
    """Log a snapshot to the rerun recording ``rec`` (keyframes on the 'keyframe' timeline)."""
    rr = import_rerun()
    rec.log("world", rr.ViewCoordinates.RDF, static=True)
    xyz = snap.poses[:, :3, 3]
    for row, frame in enumerate(snap.frames):
        rec.set_time("keyframe", sequence=int(frame))
        image = snap.image(int(frame))[0] if images and snap.paths[row] else None
        _log_camera(
            rr, rec, "world/camera", snap.poses[row], snap.calib, (snap.width, snap.height), image
        )
        rec.log("world/trajectory", rr.LineStrips3D([xyz[: row + 1]], colors=[[20, 20, 20]]))
    rows = snap.observed_patches()
    points = snap.world_points(rows)
    keep = np.isfinite(points).all(axis=1)
    rec.log(
        "world/patches",
        rr.Points3D(points[keep], colors=snap.patch_colour[rows[keep]], radii=0.01),
        static=True,
    )
    counts = np.bincount(snap.edge_batch, minlength=snap.num_batches)
    loops = [
        [snap.pose(int(snap.batch_host[b]))[:3, 3], snap.pose(int(snap.batch_target[b]))[:3, 3]]
        for b in np.nonzero((snap.batch_kind == "loop") & (counts > 0))[0]
    ]
    if loops:
        rec.log(
            "world/loops", rr.LineStrips3D(loops, colors=[[220, 30, 30]], radii=0.01), static=True
        )
    rec.log("world/keyframes", rr.Points3D(xyz, colors=[[20, 20, 20]], radii=0.02), static=True)


class LiveView:
    """A keyframe listener that logs each confirmed keyframe, its patches and the trajectory."""

    def __init__(self, rec: Any):
        self.rr = import_rerun()
        self.rec = rec
        self.rec.log("world", self.rr.ViewCoordinates.RDF, static=True)

    def __call__(self, tracker: Tracker, keyframe: Keyframe) -> None:
        rr, rec = self.rr, self.rec
        rec.set_time("keyframe", sequence=int(keyframe.frame))
        poses = tracker.keyframe_poses()
        pose = poses[keyframe.frame]
        _log_camera(
            rr,
            rec,
            "world/camera",
            pose,
            tracker.calib,
            (tracker.intrinsics.width, tracker.intrinsics.height),
            keyframe.image,
        )
        xyz = np.array([p[:3, 3] for _, p in sorted(poses.items())])
        rec.log("world/trajectory", rr.LineStrips3D([xyz], colors=[[20, 20, 20]]))
        ids = np.asarray(keyframe.patches, dtype=np.int64)
        if len(ids):
            depth = tracker.backend.depths(ids)
            ok = depth > 0
            cam = bearings(tracker.calib, tracker.graph.centre[ids[ok]]) / depth[ok, None]
            world = cam @ pose[:3, :3].T + pose[:3, 3]
            rec.log(
                f"world/patches/{keyframe.frame}",
                rr.Points3D(world, colors=tracker.graph.colour[ids[ok]], radii=0.01),
            )
        registry = tracker.backend.registry
        loops = [
            [poses[b.meta["host"]][:3, 3], poses[b.meta["target"]][:3, 3]]
            for b in registry.batches(BatchKind.LOOP)
            if b.meta.get("host") in poses and b.meta.get("target") in poses
        ]
        if loops:
            rec.log("world/loops", rr.LineStrips3D(loops, colors=[[220, 30, 30]], radii=0.01))
