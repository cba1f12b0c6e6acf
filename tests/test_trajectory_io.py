"""Trajectory files: TUM, EuRoC and KITTI round trips, DPVO's EuRoC ground truth, bad input,
and the ``mgslam eval`` command."""

from __future__ import annotations

import importlib.util
import json
from collections.abc import Callable, Sequence
from pathlib import Path

import numpy as np
import pytest
import yaml
from scipy.spatial.transform import Rotation
from shared_data import SHARED_DATA

from mgslam.cli import main as cli_main
from mgslam.errors import MgslamError
from mgslam.eval.associate import associate
from mgslam.geometry import rotation_angle
from mgslam.trajectory import (
    Trajectory,
    read_euroc_cam_txt,
    read_euroc_csv,
    read_kitti,
    read_trajectory,
    read_tum,
    write_euroc_csv,
    write_kitti,
    write_tum,
)

DATA = SHARED_DATA
needs_data = pytest.mark.skipif(
    not DATA.is_dir(), reason=f"reference data folder {DATA} is absent (set MGSLAM_DATA)"
)


def random_trajectory(seed: int, n: int = 25) -> Trajectory:
    rng = np.random.default_rng(seed)
    stamps = 1403715274.3 + np.cumsum(rng.uniform(0.04, 0.06, n))
    poses = np.tile(np.eye(4), (n, 1, 1))
    poses[:, :3, :3] = Rotation.random(n, random_state=rng).as_matrix()
    poses[:, :3, 3] = rng.normal(0.0, 3.0, (n, 3))
    return Trajectory(stamps, poses)


def assert_same_poses(a: Trajectory, b: Trajectory, atol: float) -> None:
    assert len(a) == len(b)
    assert np.allclose(a.positions, b.positions, atol=atol)
    assert np.allclose(a.poses[:, :3, :3], b.poses[:, :3, :3], atol=atol)


# --- round trips -------------------------------------------------------------------------


def test_tum_round_trip(tmp_path: Path) -> None:
    traj = random_trajectory(1)
    write_tum(tmp_path / "t.txt", traj)
    back = read_tum(tmp_path / "t.txt")
    assert np.allclose(back.timestamps, traj.timestamps, atol=1e-6)
    assert_same_poses(back, traj, 1e-7)
    assert_same_poses(read_trajectory(tmp_path / "t.txt"), traj, 1e-7)


def test_euroc_csv_round_trip(tmp_path: Path) -> None:
    traj = random_trajectory(2)
    write_euroc_csv(tmp_path / "data.csv", traj)
    back = read_euroc_csv(tmp_path / "data.csv")
    assert np.allclose(back.timestamps, traj.timestamps, atol=1e-6)
    assert_same_poses(back, traj, 1e-7)
    assert_same_poses(read_trajectory(tmp_path / "data.csv"), traj, 1e-7)


def test_kitti_round_trip(tmp_path: Path) -> None:
    traj = random_trajectory(3)
    write_kitti(tmp_path / "poses.txt", traj)
    (tmp_path / "times.txt").write_text("".join(f"{t:.6f}\n" for t in traj.timestamps))
    back = read_kitti(tmp_path / "poses.txt", tmp_path / "times.txt")
    assert np.allclose(back.timestamps, traj.timestamps, atol=1e-6)
    assert_same_poses(back, traj, 1e-7)
    detected = read_trajectory(tmp_path / "poses.txt")
    assert_same_poses(detected, traj, 1e-7)
    assert np.array_equal(detected.timestamps, np.arange(len(traj)))  # no times: line index


def test_repeated_timestamps_are_kept(tmp_path: Path) -> None:
    # Real TUM ground truth (fr2_desk) repeats a stamp; evo keeps both poses, so do we.
    path = tmp_path / "dup.txt"
    path.write_text("1.0 0 0 0 0 0 0 1\n1.0 1 0 0 0 0 0 1\n2.0 2 0 0 0 0 0 1\n")
    assert read_tum(path).timestamps.tolist() == [1.0, 1.0, 2.0]


def test_byte_order_mark_is_skipped(tmp_path: Path) -> None:
    path = tmp_path / "bom.txt"
    path.write_bytes(b"\xef\xbb\xbf1.0 0 0 0 0 0 0 1\n2.0 1 0 0 0 0 0 1\n")
    assert len(read_trajectory(path)) == 2


# --- DPVO's EuRoC camera ground truth ---------------------------------------------------


def _cam0_t_bs() -> np.ndarray:
    text = (DATA / "euroc_v101_micro" / "mav0" / "cam0" / "sensor.yaml").read_text()
    body = text.split("\n", 1)[1] if text.startswith("%YAML") else text  # OpenCV-style header
    return np.asarray(yaml.safe_load(body)["T_BS"]["data"], dtype=np.float64).reshape(4, 4)


@needs_data
def test_euroc_cam_txt_rotations_are_proper() -> None:
    traj = read_euroc_cam_txt(DATA / "trajectories" / "euroc" / "V1_01_easy.txt")
    rot = traj.poses[:, :3, :3]
    assert len(traj) == 2871
    assert np.allclose(np.linalg.det(rot), 1.0, atol=1e-9)
    assert np.allclose(np.einsum("nji,njk->nik", rot, rot), np.eye(3), atol=1e-9)
    assert np.all(np.diff(traj.timestamps) > 0)


@needs_data
def test_euroc_cam_txt_agrees_with_body_ground_truth_moved_to_cam0() -> None:
    cam = read_euroc_cam_txt(DATA / "trajectories" / "euroc" / "V1_02_medium.txt")
    body = read_euroc_csv(
        DATA / "trajectories" / "euroc" / "V102_groundtruth_euroc_format.csv",
        body_to_camera=_cam0_t_bs(),
    )
    gt_idx, cam_idx = associate(body, cam, max_diff=0.001)
    assert len(cam_idx) == len(cam)
    centres = np.linalg.norm(body.positions[gt_idx] - cam.positions[cam_idx], axis=1)
    r_body = body.poses[gt_idx, :3, :3]
    r_cam = cam.poses[cam_idx, :3, :3]
    angles = rotation_angle(np.swapaxes(r_body, 1, 2) @ r_cam)
    assert centres.max() < 1e-3
    assert angles.max() < 1e-3
    # The file's quaternion is world-to-camera: read as camera-to-world it would be far off.
    not_inverted = rotation_angle(np.swapaxes(r_body, 1, 2) @ np.swapaxes(r_cam, 1, 2))
    assert np.median(not_inverted) > 0.1


@needs_data
def test_every_reference_file_reads() -> None:
    files = sorted((DATA / "trajectories").glob("*/*.txt")) + sorted(
        (DATA / "reference_estimates").glob("*.txt")
    )
    for path in files:
        if path.name.endswith("_times.txt"):
            continue
        traj = read_trajectory(path)
        assert len(traj) > 10, path
        assert np.all(np.isfinite(traj.poses)), path


# --- malformed input ---------------------------------------------------------------------

GOOD = "1.0 0 0 0 0 0 0 1\n"


@pytest.mark.parametrize(
    ("reader", "text", "line", "message"),
    [
        (read_tum, GOOD + "# comment\n2.0 0 0 0 0 0 1\n", 3, "expected 8 numbers, found 7"),
        (read_tum, GOOD + "2.0 0 0 x 0 0 0 1\n", 2, "not a number"),
        (read_tum, GOOD + "2.0 0 0 0 0 0 0 1\n0.5 0 0 0 0 0 0 1\n", 3, "earlier"),
        (read_tum, GOOD + "\n2.0 0 0 0 0 0 0 0\n", 3, "zero quaternion"),
        (read_tum, GOOD + "2.0 0 0 nan 0 0 0 1\n", 2, "non-finite"),
        (read_trajectory, GOOD + "2.0 0 0 0 0 0 0 1 5\n", 2, "expected 8 numbers, found 9"),
        (read_euroc_csv, "#h\n1000,0,0,0,1,0,0,0\n2000,0,0,0\n", 3, "at least 8"),
        (read_euroc_csv, "1000,0,0,0,1,0,0,0\n2000,0,0,0,1,0,a,0\n", 2, "not a number"),
        (read_euroc_csv, "2000,0,0,0,1,0,0,0\n1000,0,0,0,1,0,0,0\n", 2, "earlier"),
        (read_euroc_csv, "1000,0,0,0,1,0,0,0\n2000,0,0,0,0,0,0,0\n", 2, "zero quaternion"),
        (read_euroc_cam_txt, "2e18 0 0 0 1 0 0 0\n1e18 0 0 0 1 0 0 0\n", 2, "earlier"),
        (read_euroc_cam_txt, "1e18 0 0 0 1 0 0 0\n2e18 0 0 0 0 0 0 0\n", 2, "zero quaternion"),
        (read_kitti, "1 0 0 0 0 1 0 0 0 0 1 0\n1 0 0 0 0 1 0 0 0 0 1\n", 2, "expected 12"),
        (read_kitti, "1 0 0 0 0 1 0 0 0 0 1 0\n2 0 0 0 0 1 0 0 0 0 1 0\n", 2, "not a rotation"),
    ],
)
def test_malformed_lines_name_file_and_line(
    tmp_path: Path, reader: Callable[[Path], Trajectory], text: str, line: int, message: str
) -> None:
    path = tmp_path / "bad.txt"
    path.write_text(text)
    with pytest.raises(MgslamError, match=message) as info:
        reader(path)
    assert info.value.path == str(path) and info.value.line == line
    assert str(info.value).startswith(f"{path}:{line}: ")


def test_missing_and_empty_files(tmp_path: Path) -> None:
    with pytest.raises(MgslamError, match="no such file"):
        read_trajectory(tmp_path / "absent.txt")
    (tmp_path / "empty.txt").write_text("# only a comment\n\n")
    with pytest.raises(MgslamError, match="no poses"):
        read_trajectory(tmp_path / "empty.txt")
    with pytest.raises(MgslamError, match="not a file"):
        read_trajectory(tmp_path)


# --- the command -------------------------------------------------------------------------


@pytest.fixture
def cli(monkeypatch: pytest.MonkeyPatch) -> Callable[[Sequence[str] | None], int]:
    """``mgslam.cli.main.main`` with the subcommands whose modules exist (others may be absent
    while the project is being built)."""
    present = tuple(
        name
        for name in cli_main.SUBCOMMANDS
        if importlib.util.find_spec(f"mgslam.cli.{name}_cmd") is not None
    )
    monkeypatch.setattr(cli_main, "SUBCOMMANDS", present)
    return cli_main.main


def _write_pair(tmp_path: Path) -> tuple[Path, Path]:
    gt = random_trajectory(4, n=40)
    rng = np.random.default_rng(5)
    poses = gt.poses.copy()
    poses[:, :3, 3] = 0.5 * poses[:, :3, 3] + rng.normal(0.0, 0.01, (len(gt), 3))
    write_tum(tmp_path / "gt.txt", gt)
    write_tum(tmp_path / "est.txt", Trajectory(gt.timestamps, poses))
    return tmp_path / "gt.txt", tmp_path / "est.txt"


def test_cli_eval_writes_json_and_plot(
    tmp_path: Path, cli: Callable[[Sequence[str] | None], int], capsys: pytest.CaptureFixture[str]
) -> None:
    gt, est = _write_pair(tmp_path)
    out = tmp_path / "out"
    argv = ["eval", "--gt", str(gt), "--est", str(est), "--delta", "2"]
    argv += ["--json", str(out / "ate.json"), "--plot", str(out / "ate.png")]
    assert cli(argv) == 0
    figures = json.loads((out / "ate.json").read_text())
    assert figures["align"] == "sim3" and figures["matched"] == 40 and figures["rpe.delta"] == 2
    assert figures["scale"] == pytest.approx(2.0, rel=0.05)
    assert figures["ate.rmse"] < 0.05
    assert (out / "ate.png").read_bytes()[:4] == b"\x89PNG"
    printed = capsys.readouterr().out
    assert "ATE rmse" in printed and f"{figures['ate.rmse']:.6f}" in printed


def test_cli_eval_malformed_file_exits_2_with_one_line(
    tmp_path: Path, cli: Callable[[Sequence[str] | None], int], capsys: pytest.CaptureFixture[str]
) -> None:
    gt, est = _write_pair(tmp_path)
    with est.open("a") as handle:
        handle.write("9999999999.0 1 2 3\n")
    assert cli(["eval", "--gt", str(gt), "--est", str(est)]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith("mgslam eval: error: ")
    assert f"{est}:42: expected 8 numbers" in err
    assert "Traceback" not in err
