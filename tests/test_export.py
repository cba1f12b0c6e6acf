"""Exports of a short synthetic run: COLMAP model (read back with pycolmap), PLY, trajectories."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import open3d as o3d
import pycolmap
import pytest

from mgslam.cli.main import main
from mgslam.geometry import invert_pose
from mgslam.inspect.graph import GraphSnapshot
from mgslam.trajectory import read_euroc_csv, read_kitti, read_tum


@pytest.fixture(scope="module")
def run_dir(synthetic_run_dir: Path) -> Path:
    return synthetic_run_dir


@pytest.fixture(scope="module")
def snap(run_dir: Path) -> GraphSnapshot:
    return GraphSnapshot.load(run_dir)


def _cam_from_world(image: pycolmap.Image) -> np.ndarray:
    pose = image.cam_from_world
    pose = pose() if callable(pose) else pose
    return np.asarray(pose.matrix())


def test_colmap_export_reads_back(run_dir: Path, snap: GraphSnapshot, tmp_path: Path) -> None:
    out = tmp_path / "colmap"
    assert main(["export", "colmap", str(run_dir), "--out", str(out)]) == 0
    rec = pycolmap.Reconstruction(str(out / "sparse" / "0"))
    assert rec.num_images() == rec.num_reg_images() == len(snap.frames)
    camera = rec.cameras[1]
    assert (camera.width, camera.height) == (snap.width, snap.height)
    np.testing.assert_allclose(camera.params, snap.calib)
    by_name = {image.name: image for image in rec.images.values()}
    for frame, pose in zip(snap.frames, snap.poses, strict=True):
        image = by_name[f"{int(frame):06d}.png"]
        np.testing.assert_allclose(_cam_from_world(image), invert_pose(pose)[:3], atol=1e-6)
        picture = cv2.imread(str(out / "images" / image.name))
        assert picture.shape == (snap.height, snap.width, 3) and picture.std() > 5
    observed = snap.observed_patches()
    finite = np.isfinite(snap.world_points(observed)).all(axis=1)
    assert rec.num_points3D() == int(finite.sum()) > 100
    # every point is seen by its host and at least one target, and reprojects where flow put it
    assert min(p.track.length() for p in rec.points3D.values()) >= 2
    assert rec.compute_mean_reprojection_error() < 1.0
    # a non-empty folder is refused unless --overwrite
    assert main(["export", "colmap", str(run_dir), "--out", str(out)]) == 2
    assert main(["export", "colmap", str(run_dir), "--out", str(out), "--overwrite"]) == 0


def test_ply_export(run_dir: Path, snap: GraphSnapshot, tmp_path: Path) -> None:
    out = tmp_path / "points.ply"
    assert main(["export", "ply", str(run_dir), "--out", str(out)]) == 0
    cloud = o3d.io.read_point_cloud(str(out))
    rows = snap.observed_patches()
    expected = snap.world_points(rows)
    keep = np.isfinite(expected).all(axis=1)
    np.testing.assert_allclose(np.asarray(cloud.points), expected[keep], rtol=1e-6, atol=1e-6)
    colours = np.round(np.asarray(cloud.colors) * 255).astype(int)
    np.testing.assert_array_equal(colours, snap.patch_colour[rows[keep]])


@pytest.mark.parametrize("fmt", ["kitti", "euroc", "tum"])
def test_trajectory_exports(run_dir: Path, snap: GraphSnapshot, tmp_path: Path, fmt: str) -> None:
    tracked = read_tum(run_dir / "trajectory.tum")
    out = tmp_path / f"traj.{fmt}"
    args = ["export", fmt, str(run_dir), "--out", str(out)]
    times = tmp_path / "times.txt"
    assert main(args + (["--times", str(times)] if fmt == "kitti" else [])) == 0
    readers = {"kitti": lambda f: read_kitti(f), "euroc": read_euroc_csv, "tum": read_tum}
    back = read_kitti(out, times) if fmt == "kitti" else readers[fmt](out)
    assert len(back) == len(tracked) > len(snap.frames)
    np.testing.assert_allclose(back.positions, tracked.positions, atol=1e-6)
    np.testing.assert_allclose(back.timestamps, tracked.timestamps, atol=1e-6)
    assert main(["export", fmt, str(run_dir), "--out", str(out), "--keyframes"]) == 2  # exists
    assert main(["export", fmt, str(run_dir), "--out", str(out), "--keyframes", "--overwrite"]) == 0
    keyframes = readers[fmt](out)
    assert len(keyframes) == len(snap.frames)
    np.testing.assert_allclose(keyframes.positions, snap.poses[:, :3, 3], atol=1e-6)


def test_export_of_a_missing_run(tmp_path: Path, capsys) -> None:
    assert main(["export", "ply", str(tmp_path / "nope"), "--out", str(tmp_path / "x.ply")]) == 2
    assert "nope" in capsys.readouterr().err
