"""Synthetic sequences: genuine TUM folders whose images agree with their depth and poses."""

from __future__ import annotations

import json
import os
from pathlib import Path

import cv2
import numpy as np
import pytest
from shared_data import SHARED_DATA

from mgslam.camera import Intrinsics
from mgslam.cli.main import main
from mgslam.data import synthetic
from mgslam.data.blur import exposure_blur, frame_velocity
from mgslam.data.synthetic import (
    FURNITURE_CLEARANCE,
    WALL_MARGIN,
    build_scene,
    camera_path,
    render_sequence,
    render_view,
    synthetic_intrinsics,
)
from mgslam.data.synthetic_cache import cached_sequence, default_sequence_dir, sequence_complete
from mgslam.data.synthetic_render import camera_rays
from mgslam.data.synthetic_scene import ROOM_MAX, ROOM_MIN
from mgslam.errors import MgslamError
from mgslam.geometry import invert_pose, look_at, rotation_angle
from mgslam.trajectory import Trajectory, read_tum, write_tum

SHARED = SHARED_DATA
FR1_XYZ = SHARED / "trajectories" / "tum" / "freiburg1_xyz-groundtruth.txt"


@pytest.fixture(scope="module")
def loop_seq(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("synth") / "loop"
    return render_sequence(
        out, "loop", frames=48, rate=15.0, seed=0, width=160, height=120, progress=False
    )


@pytest.fixture(scope="module")
def line_seq(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("synth") / "line"
    return render_sequence(
        out, "line", frames=16, rate=15.0, seed=0, width=160, height=120, progress=False
    )


def _listing(path: Path) -> list[tuple[str, str]]:
    lines = path.read_text().splitlines()
    assert all(line.startswith("#") for line in lines[:3])
    rows = [line.split() for line in lines[3:]]
    assert all(len(row) == 2 for row in rows)
    return [(row[0], row[1]) for row in rows]


def _load(folder: Path) -> tuple[list[np.ndarray], list[np.ndarray], Trajectory, Intrinsics]:
    """Grey images, depth in metres, ground truth and intrinsics read back from the files."""
    rgb = _listing(folder / "rgb.txt")
    depth = _listing(folder / "depth.txt")
    grey = [
        cv2.imread(str(folder / name), cv2.IMREAD_GRAYSCALE).astype(np.float32) for _, name in rgb
    ]
    depths = [
        cv2.imread(str(folder / name), cv2.IMREAD_UNCHANGED).astype(np.float32) / 5000.0
        for _, name in depth
    ]
    fx, fy, cx, cy = (float(v) for v in (folder / "calibration.txt").read_text().split())
    h, w = grey[0].shape
    return grey, depths, read_tum(folder / "groundtruth.txt"), Intrinsics(fx, fy, cx, cy, w, h)


def _warp(
    grey_j: np.ndarray,
    depth_i: np.ndarray,
    depth_j: np.ndarray,
    t_wi: np.ndarray,
    t_wj: np.ndarray,
    k: Intrinsics,
) -> tuple[np.ndarray, np.ndarray]:
    """Image j resampled at where frame i's pixels land in it, and where that is valid."""
    h, w = depth_i.shape
    u, v = np.meshgrid(np.arange(w, dtype=np.float64), np.arange(h, dtype=np.float64))
    d = depth_i.astype(np.float64)
    pts = np.stack([(u - k.cx) / k.fx * d, (v - k.cy) / k.fy * d, d, np.ones_like(d)], axis=-1)
    t_ji = invert_pose(t_wj) @ t_wi
    q = pts @ t_ji.T
    z = q[..., 2]
    safe = np.where(z > 1e-3, z, 1.0)
    uj = (k.fx * q[..., 0] / safe + k.cx).astype(np.float32)
    vj = (k.fy * q[..., 1] / safe + k.cy).astype(np.float32)
    inside = (d > 0) & (z > 0.1) & (uj >= 0) & (uj <= w - 1) & (vj >= 0) & (vj <= h - 1)
    seen = cv2.remap(depth_j, uj, vj, cv2.INTER_NEAREST)
    unoccluded = np.abs(seen - z) < 0.03 * z
    warped = cv2.remap(grey_j, uj, vj, cv2.INTER_LINEAR)
    return warped, inside & unoccluded


def test_folder_is_genuine_tum(loop_seq: Path) -> None:
    rgb = _listing(loop_seq / "rgb.txt")
    depth = _listing(loop_seq / "depth.txt")
    assert len(rgb) == len(depth) == 48
    gt = read_tum(loop_seq / "groundtruth.txt")
    assert np.allclose(gt.timestamps, [float(s) for s, _ in rgb])
    assert np.allclose(np.diff(gt.timestamps), 1 / 15.0, atol=2e-6)
    for (stamp, name), (dstamp, dname) in zip(rgb, depth, strict=True):
        assert stamp == dstamp and name == f"rgb/{stamp}.png" and dname == f"depth/{stamp}.png"
    image = cv2.imread(str(loop_seq / rgb[0][1]), cv2.IMREAD_UNCHANGED)
    assert image.shape == (120, 160, 3) and image.dtype == np.uint8
    dimage = cv2.imread(str(loop_seq / depth[0][1]), cv2.IMREAD_UNCHANGED)
    assert dimage.shape == (120, 160) and dimage.dtype == np.uint16
    metres = dimage / 5000.0
    assert metres.min() > 0.3 and metres.max() < 11.0  # all pixels hit the closed room
    calib = [float(v) for v in (loop_seq / "calibration.txt").read_text().split()]
    k = synthetic_intrinsics(160, 120)
    assert calib == pytest.approx([k.fx, k.fy, k.cx, k.cy])
    assert synthetic_intrinsics().vector.tolist() == [525.0, 525.0, 319.5, 239.5]
    info = json.loads((loop_seq / "synthetic.json").read_text())
    assert info["path"] == "loop" and info["frames"] == 48 and info["rate"] == 15.0
    assert info["seed"] == 0 and (info["width"], info["height"]) == (160, 120)
    assert 12.0 < info["path_length_m"] < 14.0
    assert not list(loop_seq.parent.glob(".*.tmp"))
    umask = os.umask(0)
    os.umask(umask)
    assert (loop_seq / "groundtruth.txt").stat().st_mode & 0o777 == 0o666 & ~umask
    assert sequence_complete(loop_seq)


def test_same_seed_same_images_other_seed_other_images() -> None:
    k = synthetic_intrinsics(80, 60)
    pose = camera_path("loop", 40, 15.0, 0).poses[3]
    rgb_a, depth_a = render_view(build_scene(0), pose, k)
    rgb_b, depth_b = render_view(build_scene(0), pose, k)
    assert np.array_equal(rgb_a, rgb_b) and np.array_equal(depth_a, depth_b)
    rgb_c, _ = render_view(build_scene(1), pose, k)
    assert np.abs(rgb_a.astype(int) - rgb_c.astype(int)).mean() > 10
    assert not np.array_equal(
        camera_path("loop", 40, 15.0, 0).poses, camera_path("loop", 40, 15.0, 1).poses
    )


def test_sequences_are_deterministic(tmp_path: Path) -> None:
    a = render_sequence(tmp_path / "a", "line", 3, 15.0, 2, 64, 48, progress=False)
    b = render_sequence(tmp_path / "b", "line", 3, 15.0, 2, 64, 48, progress=False)
    for sub in ("rgb", "depth"):
        for file in sorted((a / sub).iterdir()):
            assert np.array_equal(
                cv2.imread(str(file), -1), cv2.imread(str(b / sub / file.name), -1)
            )
    assert (a / "groundtruth.txt").read_text() == (b / "groundtruth.txt").read_text()


def test_loop_returns_to_its_start(loop_seq: Path) -> None:
    # the last frame sees again most of what the first one saw
    _, depths, gt, k = _load(loop_seq)
    _, valid = _warp(depths[-1], depths[0], depths[-1], gt.poses[0], gt.poses[-1], k)
    assert valid.mean() > 0.5
    for seed in (0, 1, 2):
        traj = camera_path("loop", 400, 15.0, seed)
        p, r = traj.positions, traj.poses[:, :3, :3]
        steps = np.linalg.norm(np.diff(p, axis=0), axis=1)
        turns = rotation_angle(np.einsum("nji,njk->nik", r[:-1], r[1:]))
        # the step from the last frame back to the first is like every other step
        assert np.linalg.norm(p[-1] - p[0]) < 1.2 * max(steps[0], steps[-1])
        assert rotation_angle(r[-1].T @ r[0]) < 1.2 * max(turns[0], turns[-1]) + 1e-6
        assert np.linalg.norm(p - p[0], axis=1).max() > 3.0  # it really goes round
        assert 12.0 < traj.path_length() < 14.0
        assert turns.max() < 3 * np.median(turns) + 0.01  # smooth yaw, no jumps


def test_line_never_returns(line_seq: Path) -> None:
    traj = camera_path("line", 400, 15.0, 0)
    p = traj.positions
    assert np.linalg.norm(p[200:] - p[0], axis=1).min() > 2.5
    assert np.linalg.norm(p[-1] - p[0]) > 5.0
    # nothing frame 0 sees is in view in the second half of the sequence
    _, depths, gt, k = _load(line_seq)
    for j in range(8, 16):
        warped, valid = _warp(
            np.zeros_like(depths[j]), depths[0], depths[j], gt.poses[0], gt.poses[j], k
        )
        assert valid.mean() < 0.01, j


def test_paths_stay_clear_of_walls_and_furniture() -> None:
    for seed in range(4):
        scene = build_scene(seed)
        for kind in ("loop", "line"):
            p = camera_path(kind, 300, 15.0, seed).positions
            assert np.all(p >= ROOM_MIN + WALL_MARGIN) and np.all(p <= ROOM_MAX - WALL_MARGIN)
            assert scene.clearance(p).min() > FURNITURE_CLEARANCE, (seed, kind)
            # and no ray from the camera is blocked within 0.3 m (not inside anything)
            k = synthetic_intrinsics(32, 24)
            for pose in camera_path(kind, 12, 15.0, seed).poses:
                _, depth = render_view(scene, pose, k, supersample=1)
                assert depth.min() > 0.3


def test_path_from_a_tum_file_fits_the_room(tmp_path: Path) -> None:
    if not FR1_XYZ.is_file():
        pytest.skip(f"reference trajectory {FR1_XYZ} is absent (set MGSLAM_DATA)")
    traj = camera_path(FR1_XYZ, 60, 15.0, 0)
    assert len(traj) == 60 and np.allclose(traj.timestamps, np.arange(60) / 15.0)
    p = traj.positions
    assert np.all(p >= ROOM_MIN + WALL_MARGIN) and np.all(p <= ROOM_MAX - WALL_MARGIN)
    assert build_scene(0).clearance(p).min() >= FURNITURE_CLEARANCE
    # the real motion is kept: relative rotations and distances match the file (no scaling)
    source = read_tum(FR1_XYZ)
    times = source.timestamps[0] + traj.timestamps
    near = np.abs(source.timestamps[None, :] - times[:, None]).argmin(axis=1)
    close = np.abs(source.timestamps[near] - times) < 0.002
    assert close.sum() >= 10
    src = source.poses[near[close]]
    out = traj.poses[close]
    rel_src = np.einsum("ji,njk->nik", src[0, :3, :3], src[:, :3, :3])
    rel_out = np.einsum("ji,njk->nik", out[0, :3, :3], out[:, :3, :3])
    assert rotation_angle(np.einsum("nji,njk->nik", rel_src, rel_out)).max() < np.radians(0.5)
    dist_src = np.linalg.norm(src[:, :3, 3] - src[0, :3, 3], axis=1)
    dist_out = np.linalg.norm(out[:, :3, 3] - out[0, :3, 3], axis=1)
    assert np.allclose(dist_src, dist_out, atol=0.005)
    folder = render_sequence(tmp_path / "fr1", FR1_XYZ, 4, 15.0, 0, 48, 36, progress=False)
    info = json.loads((folder / "synthetic.json").read_text())
    assert info["path_kind"] == "file" and info["placement"]["scale"] == 1.0


def test_large_trajectory_is_scaled_into_the_room(tmp_path: Path) -> None:
    stamps = np.linspace(0.0, 10.0, 101)
    poses = [look_at(np.array([x, 0.0, 1.5]), np.array([x + 1.0, 0.3, 1.4])) for x in stamps * 5]
    source = tmp_path / "long.txt"
    write_tum(source, Trajectory(stamps, np.asarray(poses)))
    traj = camera_path(source, 400, 15.0, 0)
    assert len(traj) == 151  # 10 s at 15 Hz: fewer than asked
    p = traj.positions
    assert np.all(p >= ROOM_MIN + WALL_MARGIN) and np.all(p <= ROOM_MAX - WALL_MARGIN)
    assert build_scene(0).clearance(p).min() >= FURNITURE_CLEARANCE
    assert 3.0 < traj.path_length() < 7.0  # 50 m scaled down


def test_rendered_images_agree_with_depth_and_poses(loop_seq: Path) -> None:
    grey, depths, gt, k = _load(loop_seq)
    wrong = gt.poses.copy()
    wrong[:, :3, 3] += np.array([0.08, -0.05, 0.04])
    for i in (0, 11, 23, 37):
        j = i + 1
        warped, valid = _warp(grey[j], depths[i], depths[j], gt.poses[i], gt.poses[j], k)
        assert valid.mean() > 0.4
        err = np.abs(warped - grey[i])[valid].mean()
        plain = np.abs(grey[j] - grey[i]).mean()
        warped_bad, valid_bad = _warp(grey[j], depths[i], depths[j], gt.poses[i], wrong[j], k)
        bad = np.abs(warped_bad - grey[i])[valid & valid_bad].mean()
        assert err < 8.0, (i, err)
        assert plain > 2.5 * err and bad > 2.0 * err, (i, err, plain, bad)


def test_textures_are_rich_and_trackable() -> None:
    scene = build_scene(0)
    traj = camera_path("loop", 400, 15.0, 0)
    k = synthetic_intrinsics(320, 240)
    for i in (0, 150, 300):
        rgb0, depth0 = render_view(scene, traj.poses[i], k)
        rgb1, depth1 = render_view(scene, traj.poses[i + 1], k)
        g0 = cv2.cvtColor(rgb0, cv2.COLOR_RGB2GRAY)
        g1 = cv2.cvtColor(rgb1, cv2.COLOR_RGB2GRAY)
        gx = cv2.Sobel(g0.astype(np.float32), cv2.CV_32F, 1, 0, ksize=3) / 8.0
        gy = cv2.Sobel(g0.astype(np.float32), cv2.CV_32F, 0, 1, ksize=3) / 8.0
        strong = np.hypot(gx, gy) > 4.0  # grey levels per pixel
        assert strong.mean() > 0.5, (i, strong.mean())
        # Lucas-Kanade follows a grid of points as far as the ground truth says they move
        ys, xs = np.mgrid[20:220:10, 20:300:10]
        pts = np.stack([xs.ravel(), ys.ravel()], axis=1).astype(np.float32)
        d = depth0[ys.ravel(), xs.ravel()].astype(np.float64)
        cam = np.stack(
            [(pts[:, 0] - k.cx) / k.fx * d, (pts[:, 1] - k.cy) / k.fy * d, d, np.ones_like(d)]
        )
        q = invert_pose(traj.poses[i + 1]) @ traj.poses[i] @ cam
        truth = np.stack([k.fx * q[0] / q[2] + k.cx, k.fy * q[1] / q[2] + k.cy], axis=1)
        tracked, status, _ = cv2.calcOpticalFlowPyrLK(g0, g1, pts[:, None], None, winSize=(11, 11))
        err = np.linalg.norm(tracked[:, 0] - truth, axis=1)[status.ravel() == 1]
        assert len(err) > 0.9 * len(pts) and np.median(err) < 0.3, (i, np.median(err))


def test_distorted_cameras_render_the_distorted_rays() -> None:
    k = Intrinsics(70.0, 70.0, 39.5, 29.5, 80, 60, distortion=(-0.28, 0.07, 0.0002, 0.00002))
    pose = camera_path("loop", 40, 15.0, 0).poses[0]
    rgb, depth = render_view(build_scene(0), pose, k)
    assert rgb.shape == (60, 80, 3) and depth.min() > 0
    rays = camera_rays(k)
    x, y = rays[:, 0], rays[:, 1]
    pts = np.stack([x, y, np.ones_like(x)], axis=1).astype(np.float64)
    pix, _ = cv2.projectPoints(pts, np.zeros(3), np.zeros(3), k.K, np.asarray(k.distortion))
    u, v = np.meshgrid(np.arange(80), np.arange(60))
    assert np.abs(pix[:, 0] - np.stack([u.ravel(), v.ravel()], axis=1)).max() < 0.05


def test_bad_input_and_existing_folders(tmp_path: Path) -> None:
    with pytest.raises(MgslamError, match="frames"):
        render_sequence(tmp_path / "a", frames=1, progress=False)
    with pytest.raises(MgslamError, match="width"):
        render_sequence(tmp_path / "a", width=4, progress=False)
    with pytest.raises(MgslamError, match="nothere.txt"):
        render_sequence(tmp_path / "a", path=str(tmp_path / "nothere.txt"), progress=False)
    broken = tmp_path / "broken.txt"
    broken.write_text("# header\n0.0 1 2 3 0 0 0 1\n0.1 1 2 x 0 0 0 1\n")
    with pytest.raises(MgslamError, match=r"broken.txt:3"):
        camera_path(broken, 10, 15.0, 0)
    occupied = tmp_path / "occupied"
    occupied.mkdir()
    (occupied / "notes.txt").write_text("mine")
    with pytest.raises(MgslamError, match="not empty"):
        render_sequence(occupied, frames=2, width=32, height=24, progress=False)
    with pytest.raises(MgslamError, match="refusing"):
        render_sequence(occupied, frames=2, width=32, height=24, progress=False, overwrite=True)
    assert (occupied / "notes.txt").read_text() == "mine"
    seq = render_sequence(tmp_path / "seq", frames=2, width=32, height=24, progress=False)
    render_sequence(seq, frames=3, width=32, height=24, progress=False, overwrite=True)
    assert len(list((seq / "rgb").iterdir())) == 3


def test_a_failed_render_leaves_no_folder(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    calls = []

    def failing(*args: object, **kwargs: object) -> tuple[np.ndarray, np.ndarray]:
        calls.append(1)
        if len(calls) > 2:
            raise RuntimeError("boom")
        return render_view(*args, **kwargs)  # type: ignore[arg-type]

    monkeypatch.setattr(synthetic, "render_view", failing)
    with pytest.raises(RuntimeError, match="boom"):
        render_sequence(tmp_path / "out", frames=5, width=32, height=24, progress=False)
    assert list(tmp_path.iterdir()) == []


def test_cached_sequence_renders_once_and_repairs(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    folder = tmp_path / "cache" / "seq"
    args = ("loop", 4, 15.0, 0, 32, 24, False)
    assert cached_sequence(folder, *args) == folder
    stamp = (folder / "synthetic.json").stat().st_mtime_ns
    assert cached_sequence(folder, *args) == folder
    assert (folder / "synthetic.json").stat().st_mtime_ns == stamp  # not rendered again
    victim = sorted((folder / "rgb").iterdir())[2]
    victim.unlink()
    assert not sequence_complete(folder)
    cached_sequence(folder, *args)
    assert victim.is_file() and sequence_complete(folder)
    assert not sequence_complete(folder, {"frames_requested": 400})
    monkeypatch.setenv("MGSLAM_CACHE", str(tmp_path / "env"))
    assert default_sequence_dir() == tmp_path / "env" / "synthetic" / "loop-400-15hz-s0"
    assert default_sequence_dir(tmp_path / "x") == tmp_path / "x" / "synthetic" / "loop-400-15hz-s0"


def test_cli(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "cli"
    argv = [
        "synth",
        "--out",
        str(out),
        "--frames",
        "3",
        "--width",
        "32",
        "--height",
        "24",
        "--quiet",
    ]
    assert main(argv + ["--path", "line", "--seed", "3", "--rate", "10"]) == 0
    printed = capsys.readouterr().out
    assert str(out) in printed and "3 frames" in printed
    info = json.loads((out / "synthetic.json").read_text())
    assert info["path"] == "line" and info["seed"] == 3 and info["rate"] == 10.0
    assert main(argv) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "not empty" in err[0]
    assert main(argv + ["--overwrite"]) == 0


def _gradient_energy(img: np.ndarray, axis: int) -> float:
    return float(np.abs(np.diff(img[20:-20, 20:-20].astype(float), axis=axis)).mean())


def test_exposure_blur_smears_along_the_camera_motion():
    rng = np.random.default_rng(2)
    grey = cv2.GaussianBlur(rng.uniform(0, 255, (120, 160)).astype(np.float32), (0, 0), 1.0)
    grey = cv2.normalize(grey, None, 0, 255, cv2.NORM_MINMAX).astype(np.uint8)
    depth = np.full(grey.shape, 2.0, np.float32)
    calib = Intrinsics(fx=150.0, fy=150.0, cx=80.0, cy=60.0, width=160, height=120)
    yaw = np.eye(4)
    yaw[:3, :3] = cv2.Rodrigues(np.array([[0.0], [0.1], [0.0]]))[0]  # about the camera's y axis
    assert np.array_equal(exposure_blur(grey, depth, calib, yaw, 0.0), grey)
    blurred = exposure_blur(grey, depth, calib, yaw, 0.5)  # about 7.5 px of horizontal sweep
    across = _gradient_energy(blurred, 1) / _gradient_energy(grey, 1)  # measured 0.22
    along = _gradient_energy(blurred, 0) / _gradient_energy(grey, 0)  # 0.56 (resampling softens)
    assert across < 0.3 and along > 2 * across
    # a pure forward motion smears radially: nothing at the centre, most at the border
    poses = np.stack([np.eye(4)] * 3)
    poses[:, 2, 3] = [0.0, 0.2, 0.4]
    forward = frame_velocity(poses, 1)
    np.testing.assert_allclose(forward[:3, 3], [0.0, 0.0, 0.2], atol=1e-12)
    zoomed = exposure_blur(grey, depth, calib, forward, 0.5).astype(float)
    change = np.abs(zoomed - grey)
    assert change[50:70, 70:90].mean() < 0.5 * change[:20].mean()


def test_synthetic_sequence_with_exposure_blurs_the_colour_frames_only(tmp_path: Path):
    sharp = render_sequence(tmp_path / "sharp", "loop", 3, 1.0, 0, 160, 120, progress=False)
    blurred = render_sequence(
        tmp_path / "blur", "loop", 3, 1.0, 0, 160, 120, progress=False, exposure=0.8
    )
    assert json.loads((blurred / "synthetic.json").read_text())["exposure"] == 0.8
    assert "exposure" not in json.loads((sharp / "synthetic.json").read_text())
    for name in sorted(p.name for p in (sharp / "rgb").iterdir()):
        a = cv2.imread(str(sharp / "rgb" / name), cv2.IMREAD_GRAYSCALE)
        b = cv2.imread(str(blurred / "rgb" / name), cv2.IMREAD_GRAYSCALE)
        assert _gradient_energy(b, 0) + _gradient_energy(b, 1) < 0.9 * (
            _gradient_energy(a, 0) + _gradient_energy(a, 1)
        )
        depth_a = cv2.imread(str(sharp / "depth" / name), cv2.IMREAD_UNCHANGED)
        assert np.array_equal(
            depth_a, cv2.imread(str(blurred / "depth" / name), cv2.IMREAD_UNCHANGED)
        )
    with pytest.raises(MgslamError, match="exposure must be"):
        render_sequence(tmp_path / "bad", "loop", 3, 1.0, 0, 160, 120, progress=False, exposure=1.5)
