"""``mgslam export colmap``: keyframes, camera, poses and patch points as a COLMAP model.

Layout (what COLMAP and 3D Gaussian Splatting trainers open): ``OUT/images/<frame>.png`` the
keyframe images at the tracked size, ``OUT/sparse/0/`` the binary model written by
``pycolmap.Reconstruction`` (one PINHOLE camera, one registered image per keyframe, one 3D
point per observed patch whose track is its host observation plus every edge's flow target).
"""

from __future__ import annotations

import shutil
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import pycolmap

from mgslam.errors import MgslamError
from mgslam.geometry import invert_pose
from mgslam.inspect.graph import GraphSnapshot, note


@dataclass
class ColmapExport:
    """What was written."""

    model_dir: Path
    images: int
    points: int
    observations: int
    missing_images: int
    mean_reprojection_error: float


def image_name(frame: int) -> str:
    return f"{int(frame):06d}.png"


def build_reconstruction(snap: GraphSnapshot) -> pycolmap.Reconstruction:
    """The snapshot as a pycolmap reconstruction (keyframes registered, patch points tracked)."""
    rec = pycolmap.Reconstruction()
    fx, fy, cx, cy = (float(v) for v in snap.calib)
    camera = pycolmap.Camera(
        model="PINHOLE", width=snap.width, height=snap.height, params=[fx, fy, cx, cy], camera_id=1
    )
    rec.add_camera_with_trivial_rig(camera)
    rows = snap.observed_patches()
    points = snap.world_points(rows)
    finite = np.isfinite(points).all(axis=1)
    rows, points = rows[finite], points[finite]
    point_of_row = {int(r): i for i, r in enumerate(rows)}
    # the 2D observations of every keyframe: its own patches' centres, then edge flow targets
    keypoints: dict[int, list[np.ndarray]] = {int(f): [] for f in snap.frames}
    tracks: list[list[tuple[int, int]]] = [[] for _ in rows]
    counts = {int(f): 0 for f in snap.frames}

    def observe(frame: int, xy: np.ndarray, point: int) -> None:
        keypoints[frame].append(xy)
        tracks[point].append((frame, counts[frame]))
        counts[frame] += 1

    for i, r in enumerate(rows):
        observe(int(snap.patch_host[r]), snap.patch_centre[r], i)
    prow = snap.patch_rows(snap.edge_patch)
    for e in range(snap.num_edges):
        point = point_of_row.get(int(prow[e]))
        target = int(snap.edge_target[e])
        if point is not None and target in keypoints:
            observe(target, snap.edge_flow[e], point)
    image_id = {}
    for k, frame in enumerate(snap.frames, start=1):
        frame = int(frame)
        xy = np.array(keypoints[frame], dtype=np.float64).reshape(-1, 2)
        image = pycolmap.Image(name=image_name(frame), keypoints=xy, camera_id=1, image_id=k)
        cam_from_world = invert_pose(snap.poses[k - 1])[:3]
        rec.add_image_with_trivial_frame(image, pycolmap.Rigid3d(cam_from_world))
        image_id[frame] = k
    for i, r in enumerate(rows):
        track = pycolmap.Track()
        for frame, idx in tracks[i]:
            track.add_element(image_id[frame], idx)
        rec.add_point3D(points[i], track, snap.patch_colour[r].astype(np.uint8))
    rec.update_point_3d_errors()
    return rec


def export_colmap(snap: GraphSnapshot, out: Path, overwrite: bool = False) -> ColmapExport:
    """Write the COLMAP layout into ``out`` (a new or empty folder unless ``overwrite``)."""
    out = Path(out)
    if out.exists() and not out.is_dir():
        raise MgslamError("output path exists and is not a folder", out)
    if out.is_dir() and any(out.iterdir()) and not overwrite:
        raise MgslamError("output folder is not empty (use --overwrite)", out)
    if len(snap.frames) == 0:
        raise MgslamError("the snapshot has no keyframes to export", snap.path)
    rec = build_reconstruction(snap)
    tmp = out.parent / f".{out.name}.tmp"
    try:
        shutil.rmtree(tmp, ignore_errors=True)
        (tmp / "images").mkdir(parents=True)
        (tmp / "sparse" / "0").mkdir(parents=True)
        missing = 0
        for frame in snap.frames:
            image, problem = snap.image(int(frame))
            if problem:
                missing += 1
                note(f"{problem}; writing a grey image in its place")
            path = tmp / "images" / image_name(int(frame))
            if not cv2.imwrite(str(path), image[:, :, ::-1]):
                raise MgslamError("cannot write image", path)
        rec.write(str(tmp / "sparse" / "0"))
        if out.is_dir():
            shutil.rmtree(out)
        tmp.rename(out)
    except OSError as exc:
        raise MgslamError(f"cannot write the COLMAP model: {exc.strerror or exc}", out) from None
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    return ColmapExport(
        out / "sparse" / "0",
        rec.num_images(),
        rec.num_points3D(),
        rec.compute_num_observations(),
        missing,
        float(rec.compute_mean_reprojection_error()),
    )
