"""Dataset readers: layouts, timestamps, resizing, intrinsics, ground truth and bad input."""

from __future__ import annotations

import itertools
import time
import types
from pathlib import Path

import cv2
import numpy as np
import pytest
from shared_data import SHARED_DATA

from mgslam.camera import Intrinsics
from mgslam.data.base import load_rgb
from mgslam.data.calib import read_calib, read_matrix
from mgslam.data.detect import DATASET_KINDS, detect_kind, open_sequence, preset_for
from mgslam.data.euroc import EurocReader
from mgslam.data.folder import ImageFolderReader, VideoReader, associate, natural_key
from mgslam.data.replica import ReplicaReader
from mgslam.data.scannet import ScannetReader
from mgslam.data.tum import TUM_CAMERAS, TumReader, freiburg_number
from mgslam.errors import MgslamError
from mgslam.geometry import make_pose, quat_to_rot, rot_to_quat
from mgslam.trajectory import Trajectory, write_tum

SHARED = SHARED_DATA
EUROC_MICRO = SHARED / "euroc_v101_micro"
EUROC_GT = SHARED / "trajectories" / "euroc" / "V1_01_easy.txt"

W, H = 32, 24  # the configured output size in these tests
RAW_W, RAW_H = 64, 48


def textured(seed: int, width: int = RAW_W, height: int = RAW_H, offset: int = 0) -> np.ndarray:
    """A smooth random BGR texture with mean brightness shifted by ``offset``."""
    rng = np.random.default_rng(seed)
    coarse = rng.integers(0, 120, size=(height // 8 + 1, width // 8 + 1, 3)).astype(np.uint8)
    image = cv2.resize(coarse, (width, height), interpolation=cv2.INTER_LINEAR)
    return np.clip(image.astype(np.int32) + offset, 0, 255).astype(np.uint8)


def random_pose(rng: np.random.Generator) -> np.ndarray:
    q = rng.normal(size=4)
    return make_pose(quat_to_rot(q / np.linalg.norm(q)), rng.normal(size=3))


def write_image(path: Path, image: np.ndarray) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    assert cv2.imwrite(str(path), image)


def make_tum(
    root: Path,
    count: int = 4,
    calibration: str | None = None,
    groundtruth: bool = True,
    comments: int = 1,
) -> tuple[np.ndarray, list[np.ndarray]]:
    """A TUM RGB-D folder; returns frame timestamps and the ground-truth poses written."""
    stamps = 1305031102.175304 + np.arange(count) * 0.033
    lines = ["# color images"] * comments
    for i, stamp in enumerate(stamps):
        name = f"rgb/{stamp:.6f}.png"
        write_image(root / name, textured(i))
        lines.append(f"{stamp:.6f} {name}")
    (root / "rgb.txt").write_text("\n".join(lines) + "\n")
    if calibration is not None:
        (root / "calibration.txt").write_text(calibration)
    rng = np.random.default_rng(7)
    poses = [random_pose(rng) for _ in range(count)]
    if groundtruth:
        # frames 0..count-2 have a pose 5 ms off; the last frame's pose is 50 ms off (too far)
        gt_stamps = stamps + 0.005
        gt_stamps[-1] = stamps[-1] + 0.05
        write_tum(root / "groundtruth.txt", Trajectory(gt_stamps, np.stack(poses)))
    return stamps, poses


SENSOR_YAML = """%YAML:1.0
# General sensor definitions.
sensor_type: camera
T_BS:
  cols: 4
  rows: 4
  data: [0.0, -1.0, 0.0, 0.1,
         1.0, 0.0, 0.0, -0.2,
         0.0, 0.0, 1.0, 0.3,
         0.0, 0.0, 0.0, 1.0]
rate_hz: 20
resolution: [64, 48]
camera_model: pinhole
intrinsics: [40.0, 41.0, 31.0, 23.0] #fu, fv, cu, cv
distortion_model: radial-tangential
distortion_coefficients: [-0.28, 0.07, 0.0002, 0.00002]
"""

T_BS = np.array(
    [[0.0, -1.0, 0.0, 0.1], [1.0, 0.0, 0.0, -0.2], [0.0, 0.0, 1.0, 0.3], [0.0, 0.0, 0.0, 1.0]]
)


def make_euroc(root: Path, count: int = 4, yaml_text: str = SENSOR_YAML) -> tuple[list[int], list]:
    """A EuRoC ASL folder with body ground truth; returns frame ns and body poses."""
    cam0 = root / "mav0" / "cam0"
    nanos = [1403715273262142976 + i * 50_000_000 for i in range(count)]
    lines = ["#timestamp [ns],filename"]
    for i, ns in enumerate(nanos):
        write_image(cam0 / "data" / f"{ns}.png", cv2.cvtColor(textured(i), cv2.COLOR_BGR2GRAY))
        lines.append(f"{ns},{ns}.png")
    (cam0 / "data.csv").write_text("\n".join(lines) + "\n")
    (cam0 / "sensor.yaml").write_text(yaml_text)
    rng = np.random.default_rng(3)
    body = [random_pose(rng) for _ in range(count)]
    gt_dir = root / "mav0" / "state_groundtruth_estimate0"
    gt_dir.mkdir(parents=True)
    rows = ["#timestamp, p_RS_R_x [m], p_RS_R_y [m], p_RS_R_z [m], q_RS_w [], q_RS_x [], ..."]
    for ns, pose in zip(nanos, body, strict=True):
        q = rot_to_quat(pose[:3, :3])
        t = pose[:3, 3]
        values = [*t, q[3], q[0], q[1], q[2]] + [0.0] * 9
        rows.append(f"{ns + 1_000_000}," + ",".join(f"{v:.12f}" for v in values))
    (gt_dir / "data.csv").write_text("\n".join(rows) + "\n")
    return nanos, body


def expected_resized(raw: Intrinsics, width: int = W, height: int = H) -> tuple[float, ...]:
    sx, sy = width / raw.width, height / raw.height
    return (raw.fx * sx, raw.fy * sy, (raw.cx + 0.5) * sx - 0.5, (raw.cy + 0.5) * sy - 0.5)


def check_intrinsics(actual: Intrinsics, expected: tuple[float, ...]) -> None:
    assert (actual.width, actual.height) == (W, H)
    np.testing.assert_allclose(actual.vector, expected, rtol=1e-12)
    assert actual.distortion == ()


# --- calibration files ------------------------------------------------------------------------


def test_read_calib_formats(tmp_path: Path) -> None:
    path = tmp_path / "calib.txt"
    path.write_text("# fx fy cx cy\n\n517.3 516.5 318.6 255.3\n")
    assert read_calib(path) == (517.3, 516.5, 318.6, 255.3, ())
    path.write_text("500 501 320 240 0.1 -0.2 0.001 0.002\n")
    assert read_calib(path)[4] == (0.1, -0.2, 0.001, 0.002)
    path.write_text("500 501 320 240 0.1 -0.2 0.001 0.002 0.3\n")
    assert read_calib(path)[4] == (0.1, -0.2, 0.001, 0.002, 0.3)
    path.write_text("500 501 320 240 0 0 0 0\n")
    assert read_calib(path)[4] == ()


@pytest.mark.parametrize(
    ("text", "needle"),
    [
        ("# header\n500 501 320\n", ":2"),
        ("500 501 x 240\n", ":1"),
        ("500 501 320 240 0.1 0.2\n", ":1"),
        ("500 501 320 240\n500 501 320 240\n", ":2"),
        ("-500 501 320 240\n", ":1"),
        ("# nothing here\n", "no calibration line"),
    ],
)
def test_read_calib_malformed(tmp_path: Path, text: str, needle: str) -> None:
    path = tmp_path / "calib.txt"
    path.write_text(text)
    with pytest.raises(MgslamError) as info:
        read_calib(path)
    assert str(path) in str(info.value)
    assert needle in str(info.value)


def test_read_calib_missing(tmp_path: Path) -> None:
    with pytest.raises(MgslamError, match="no such calibration file"):
        read_calib(tmp_path / "absent.txt")


def test_read_matrix(tmp_path: Path) -> None:
    path = tmp_path / "m.txt"
    path.write_text("1 0 0 2\n0 1 0 3\n0 0 1 4\n0 0 0 1\n")
    np.testing.assert_array_equal(read_matrix(path)[:3, 3], [2, 3, 4])
    path.write_text("1 0 0\n")
    with pytest.raises(MgslamError, match="4x4"):
        read_matrix(path)
    path.write_text("-inf -inf -inf -inf\n" * 4)
    with pytest.raises(MgslamError, match="non-finite"):
        read_matrix(path)
    assert np.all(np.isinf(read_matrix(path, finite=False)))


# --- helpers ----------------------------------------------------------------------------------


def test_associate_nearest_within_tolerance() -> None:
    poses = np.stack([make_pose(np.eye(3), [i, 0, 0]) for i in range(3)])
    truth = Trajectory(np.array([1.0, 1.1, 1.2]), poses)
    result = associate(np.array([0.5, 0.99, 1.11, 1.19, 1.25]), truth)
    assert result[0] is None and result[4] is None
    assert [r[0, 3] for r in result[1:4]] == [0.0, 1.0, 2.0]
    assert associate(np.array([1.0]), None) == [None]


def test_natural_key_and_freiburg() -> None:
    names = ["frame10.jpg", "frame2.jpg", "frame1.jpg"]
    assert sorted(names, key=natural_key) == ["frame1.jpg", "frame2.jpg", "frame10.jpg"]
    assert freiburg_number("rgbd_dataset_freiburg2_desk") == 2
    assert freiburg_number("fr3_office") == 3
    assert freiburg_number("my_sequence") is None


# --- TUM --------------------------------------------------------------------------------------


def test_tum_freiburg1_published_calibration(tmp_path: Path) -> None:
    root = tmp_path / "rgbd_dataset_freiburg1_xyz"
    stamps, poses = make_tum(root)
    reader = TumReader(root, W, H)
    assert reader.kind == "tum"
    assert len(reader) == 4
    fx, fy, cx, cy, dist = TUM_CAMERAS[1]
    published = Intrinsics(fx, fy, cx, cy, 640, 480, dist)
    raw = reader.raw_intrinsics
    assert (raw.width, raw.height) == (RAW_W, RAW_H)  # from the first image
    assert raw.distortion == dist
    check_intrinsics(reader.intrinsics, expected_resized(published))
    assert reader.intrinsics.fx == pytest.approx(517.3 * W / 640)
    frames = list(reader)
    np.testing.assert_allclose([f.timestamp for f in frames], stamps)
    assert [f.index for f in frames] == [0, 1, 2, 3]
    for frame in frames:
        assert frame.image.shape == (H, W, 3) and frame.image.dtype == np.uint8
        assert frame.intrinsics == reader.intrinsics
    for frame, pose in zip(frames[:3], poses[:3], strict=True):
        np.testing.assert_allclose(frame.gt_pose, pose, atol=1e-8)
    assert frames[3].gt_pose is None  # nearest ground truth is 50 ms away
    truth = reader.ground_truth()
    assert truth is not None and len(truth) == 4


def test_tum_calibration_txt(tmp_path: Path) -> None:
    root = tmp_path / "synthetic_seq"
    make_tum(root, calibration="# fx fy cx cy\n50 52 31.5 23.5\n", groundtruth=False)
    reader = open_sequence(root, width=W, height=H)
    assert isinstance(reader, TumReader)
    check_intrinsics(reader.intrinsics, (25.0, 26.0, 15.5, 11.5))
    assert reader.ground_truth() is None
    assert all(f.gt_pose is None for f in reader)


def test_tum_calib_argument_wins(tmp_path: Path) -> None:
    root = tmp_path / "rgbd_dataset_freiburg1_xyz"
    make_tum(root, calibration="50 52 31.5 23.5\n")
    calib = tmp_path / "mine.txt"
    calib.write_text("60 60 32 24\n")
    reader = TumReader(root, W, H, calib=calib)
    assert reader.raw_intrinsics.fx == 60.0


def test_tum_unknown_camera_asks_for_calib(tmp_path: Path) -> None:
    root = tmp_path / "some_sequence"
    make_tum(root)
    with pytest.raises(MgslamError, match="--calib"):
        TumReader(root, W, H)


def test_tum_file_listed_but_missing_is_skipped_when_read(tmp_path: Path) -> None:
    root = tmp_path / "rgbd_dataset_freiburg3_x"
    make_tum(root, comments=2)
    missing = root / "rgb" / "1305031102.241304.png"  # frame 2, on line 5 of rgb.txt
    missing.unlink()
    reader = TumReader(root, W, H)
    assert len(reader) == len(list(reader)) + 1
    assert reader.skipped == [2]
    assert "does not exist" in reader.skip_reasons[2] and str(missing) in reader.skip_reasons[2]


def test_tum_rgb_txt_bad_lines(tmp_path: Path) -> None:
    root = tmp_path / "rgbd_dataset_freiburg3_x"
    make_tum(root)
    lines = (root / "rgb.txt").read_text().splitlines()
    (root / "rgb.txt").write_text("\n".join([lines[0], lines[2], lines[1]]) + "\n")
    with pytest.raises(MgslamError, match=r"rgb\.txt:3: timestamps are not strictly increasing"):
        TumReader(root, W, H)
    (root / "rgb.txt").write_text(lines[1] + "\nnot-a-time rgb/x.png\n")
    with pytest.raises(MgslamError, match=r"rgb\.txt:2"):
        TumReader(root, W, H)


def test_tum_empty_sequence(tmp_path: Path) -> None:
    root = tmp_path / "rgbd_dataset_freiburg1_empty"
    root.mkdir()
    (root / "rgb.txt").write_text("# timestamp filename\n")
    with pytest.raises(MgslamError, match="no frames"):
        open_sequence(root)


def test_iteration_is_lazy_and_corrupt_image_is_skipped(tmp_path: Path, capsys) -> None:
    root = tmp_path / "rgbd_dataset_freiburg3_lazy"
    make_tum(root)
    reader = TumReader(root, RAW_W, RAW_H)  # fr3 has no distortion: output equals input pixels
    paths = reader.paths
    replacement = textured(99, offset=100)
    write_image(paths[1], replacement)  # changed after opening: iteration must see the new file
    paths[2].write_bytes(b"this is not a png")
    frames = iter(reader)
    assert isinstance(frames, types.GeneratorType)
    next(frames)
    second = next(frames)
    np.testing.assert_array_equal(second.image, replacement[:, :, ::-1])
    third = next(frames)  # the corrupt frame 2 is skipped with a one-line warning
    assert third.index == 3 and reader.skipped == [2]
    warning = capsys.readouterr().err.strip().splitlines()
    assert len(warning) == 1 and "skipping frame 2" in warning[0] and str(paths[2]) in warning[0]


def test_image_of_other_size_is_skipped_on_iteration(tmp_path: Path) -> None:
    root = tmp_path / "rgbd_dataset_freiburg3_size"
    make_tum(root)
    reader = TumReader(root, W, H)
    write_image(reader.paths[3], textured(5, width=40, height=30))
    assert [f.index for f in reader] == [i for i in range(len(reader)) if i != 3]
    assert reader.skipped == [3] and "40x30" in reader.skip_reasons[3]


def test_damaged_first_frame_is_skipped_and_the_size_taken_from_the_next(tmp_path: Path) -> None:
    root = tmp_path / "rgbd_dataset_freiburg3_first"
    make_tum(root)
    first = sorted((root / "rgb").iterdir())[0]
    first.write_bytes(first.read_bytes()[:100])  # a truncated PNG
    reader = TumReader(root, W, H)
    assert [f.index for f in reader][0] == 1
    assert reader.skipped == [0] and "truncated PNG" in reader.skip_reasons[0]


# --- EuRoC ------------------------------------------------------------------------------------


def test_euroc_layout_and_body_ground_truth(tmp_path: Path) -> None:
    nanos, body = make_euroc(tmp_path / "V1_01")
    for root in (
        tmp_path / "V1_01",
        tmp_path / "V1_01" / "mav0",
        tmp_path / "V1_01" / "mav0" / "cam0",
    ):
        assert detect_kind(root) == "euroc"
        reader = open_sequence(root, width=W, height=H)
        assert isinstance(reader, EurocReader) and reader.kind == "euroc"
        assert reader.name == "V1_01"
        assert len(reader) == 4
    raw = reader.raw_intrinsics
    assert (raw.fx, raw.fy, raw.cx, raw.cy, raw.width, raw.height) == (40, 41, 31, 23, 64, 48)
    assert raw.distortion == (-0.28, 0.07, 0.0002, 0.00002)
    check_intrinsics(reader.intrinsics, expected_resized(raw))
    np.testing.assert_allclose(reader.t_bs, T_BS)
    frames = list(reader)
    np.testing.assert_allclose([f.timestamp for f in frames], np.array(nanos) * 1e-9)
    for frame, pose in zip(frames, body, strict=True):
        assert frame.image.shape == (H, W, 3)
        assert np.all(frame.image[:, :, 0] == frame.image[:, :, 1])  # grey replicated
        np.testing.assert_allclose(frame.gt_pose, pose @ T_BS, atol=1e-9)  # T_WB @ T_BS
    assert len(reader.ground_truth()) == 4


def test_euroc_gt_argument(tmp_path: Path) -> None:
    nanos, body = make_euroc(tmp_path / "seq")
    truth = Trajectory(np.array(nanos[:2]) * 1e-9 + 0.01, np.stack(body[:2]))
    write_tum(tmp_path / "gt.txt", truth)
    reader = EurocReader(tmp_path / "seq", W, H, gt=tmp_path / "gt.txt")
    poses = reader.gt_poses
    np.testing.assert_allclose(poses[1], body[1], atol=1e-8)  # TUM file: camera poses as given
    assert poses[2] is None and poses[3] is None


@pytest.mark.parametrize(
    ("old", "new", "needle"),
    [
        ("intrinsics: [40.0, 41.0, 31.0, 23.0]", "intrinsics: [40.0, 41.0]", "'intrinsics'"),
        ("resolution: [64, 48]\n", "", "'resolution'"),
        ("radial-tangential", "equidistant", "not supported"),
        ("  rows: 4\n", "  rows: [4\n", "does not parse"),
    ],
)
def test_euroc_bad_sensor_yaml(tmp_path: Path, old: str, new: str, needle: str) -> None:
    assert old in SENSOR_YAML
    make_euroc(tmp_path / "seq", yaml_text=SENSOR_YAML.replace(old, new))
    with pytest.raises(MgslamError) as info:
        EurocReader(tmp_path / "seq", W, H)
    assert "sensor.yaml" in str(info.value) and needle in str(info.value)


def test_euroc_csv_errors(tmp_path: Path) -> None:
    make_euroc(tmp_path / "seq")
    csv = tmp_path / "seq" / "mav0" / "cam0" / "data.csv"
    lines = csv.read_text().splitlines()
    csv.write_text("\n".join([*lines, "1503715273262142976,missing.png"]) + "\n")
    reader = EurocReader(tmp_path / "seq", W, H)  # a listed image that is missing: skipped
    assert len(list(reader)) == len(reader) - 1 and reader.skipped == [len(reader) - 1]
    assert "missing.png: image does not exist" in reader.skip_reasons[len(reader) - 1]
    csv.write_text(lines[0] + "\n")
    with pytest.raises(MgslamError, match="no frames"):
        open_sequence(tmp_path / "seq")


def test_euroc_real_micro_sequence() -> None:
    if not (EUROC_MICRO / "mav0" / "cam0" / "data.csv").is_file() or not EUROC_GT.is_file():
        pytest.skip(f"shared EuRoC data absent ({EUROC_MICRO}, {EUROC_GT})")
    assert detect_kind(EUROC_MICRO) == "euroc"
    reader = open_sequence(EUROC_MICRO, width=W, height=H, gt=EUROC_GT)
    assert len(reader) == 95
    raw = reader.raw_intrinsics
    assert (raw.width, raw.height) == (752, 480) and raw.is_distorted
    check_intrinsics(reader.intrinsics, expected_resized(raw))
    assert reader.intrinsics.fx == pytest.approx(458.654 * W / 752)
    stamps = reader.timestamps
    assert stamps[0] == pytest.approx(1403715273.262142976, abs=1e-6)
    assert np.allclose(np.diff(stamps), 0.05, atol=1e-3)
    for frame in itertools.islice(reader, 3):
        assert frame.image.shape == (H, W, 3) and frame.image.std() > 1.0
    # the ground truth begins 1.05 s into the recording: the first frame it covers is index 21
    truth = reader.ground_truth()
    assert truth is not None
    poses = reader.gt_poses
    first = next(i for i, p in enumerate(poses) if p is not None)
    assert first == 21 and stamps[first] == pytest.approx(truth.timestamps[0], abs=1e-6)
    np.testing.assert_allclose(poses[first], truth.poses[0])
    assert all(p is not None for p in poses[first:])
    frame = next(itertools.islice(reader, first, None))
    np.testing.assert_allclose(frame.gt_pose, truth.poses[0])


# --- Replica ----------------------------------------------------------------------------------


def test_replica_layout(tmp_path: Path) -> None:
    root = tmp_path / "room0"
    rng = np.random.default_rng(11)
    poses = [random_pose(rng) for _ in range(4)]
    for k, number in enumerate((0, 1, 2, 10)):  # numeric order, not lexical
        write_image(root / "results" / f"frame{number}.jpg", textured(k, 1200, 680, 40 * k))
        write_image(root / "results" / f"depth{number}.png", np.zeros((68, 120), np.uint16))
    (root / "traj.txt").write_text(
        "\n".join(" ".join(f"{v:.10f}" for v in p.reshape(-1)) for p in poses) + "\n"
    )
    assert detect_kind(root) == "replica"
    reader = open_sequence(root, width=W, height=H)
    assert isinstance(reader, ReplicaReader) and len(reader) == 4
    check_intrinsics(reader.intrinsics, (600 * W / 1200, 600 * H / 680, 15.5, 340 * H / 680 - 0.5))
    frames = list(reader)
    np.testing.assert_allclose([f.timestamp for f in frames], np.arange(4) / 30.0)
    means = [f.image.mean() for f in frames]
    assert means == sorted(means)  # frame10 comes last
    assert [Path(f.path).name for f in frames][-1] == "frame10.jpg"
    for frame, pose in zip(frames, poses, strict=True):
        assert frame.image.shape == (H, W, 3)
        np.testing.assert_allclose(frame.gt_pose, pose, atol=1e-9)
    (root / "traj.txt").write_text(" ".join(["1"] * 16) + "\n")
    with pytest.raises(MgslamError, match=r"traj\.txt: 1 poses for 4 frames"):
        ReplicaReader(root, W, H)


# --- ScanNet ----------------------------------------------------------------------------------


def test_scannet_layout_and_invalid_poses(tmp_path: Path) -> None:
    root = tmp_path / "scene0000_00"
    rng = np.random.default_rng(5)
    stems = (0, 1, 2, 10)
    poses = {}
    for k, stem in enumerate(stems):
        write_image(root / "color" / f"{stem}.jpg", textured(k, 80, 60, 40 * k))
        poses[stem] = random_pose(rng)
        text = "\n".join(" ".join(f"{v:.10f}" for v in row) for row in poses[stem])
        if stem == 1:
            text = "\n".join(["-inf -inf -inf -inf"] * 4)
        if stem == 10:
            text = "\n".join(["nan nan nan nan"] * 4)
        (root / "pose").mkdir(exist_ok=True)
        (root / "pose" / f"{stem}.txt").write_text(text + "\n")
    (root / "intrinsic").mkdir()
    (root / "intrinsic" / "intrinsic_color.txt").write_text(
        "70 0 39.5 0\n0 72 29.5 0\n0 0 1 0\n0 0 0 1\n"
    )
    assert detect_kind(root) == "scannet"
    reader = open_sequence(root, width=W, height=H)
    assert isinstance(reader, ScannetReader) and len(reader) == 4
    raw = reader.raw_intrinsics
    assert (raw.fx, raw.fy, raw.cx, raw.cy, raw.width, raw.height) == (70, 72, 39.5, 29.5, 80, 60)
    check_intrinsics(reader.intrinsics, expected_resized(raw))
    frames = list(reader)
    assert [Path(f.path).stem for f in frames] == ["0", "1", "2", "10"]
    np.testing.assert_allclose([f.timestamp for f in frames], np.arange(4) / 30.0)
    np.testing.assert_allclose(frames[0].gt_pose, poses[0], atol=1e-9)
    np.testing.assert_allclose(frames[2].gt_pose, poses[2], atol=1e-9)
    assert frames[1].gt_pose is None and frames[3].gt_pose is None
    assert len(reader.ground_truth()) == 2
    (root / "intrinsic" / "intrinsic_color.txt").write_text("70 0 39.5\n")
    with pytest.raises(MgslamError, match=r"intrinsic_color\.txt"):
        ScannetReader(root, W, H)


# --- image folders and videos -----------------------------------------------------------------


def write_folder(root: Path, names: list[str]) -> None:
    for k, name in enumerate(names):
        write_image(root / name, textured(k, offset=30 * k))


def test_image_folder_timestamps_and_order(tmp_path: Path) -> None:
    calib = tmp_path / "calib.txt"
    calib.write_text("50 50 31.5 23.5\n")
    cases = {
        "counters": (["000000.png", "000001.png", "000002.png"], np.arange(3) / 30.0),
        "named": (["img_10.jpg", "img_2.jpeg", "img_1.bmp"], np.arange(3) / 30.0),
        "seconds": (["1.5.png", "1.25.png", "2.0.png"], np.array([1.25, 1.5, 2.0])),
        "nanos": (
            ["1403715273262142976.png", "1403715273312143104.png"],
            np.array([1403715273.262142976, 1403715273.312143104]),
        ),
    }
    for folder, (names, stamps) in cases.items():
        write_folder(tmp_path / folder, names)
        assert detect_kind(tmp_path / folder) == "images"
        reader = open_sequence(tmp_path / folder, width=W, height=H, calib=calib)
        assert isinstance(reader, ImageFolderReader) and reader.kind == "images"
        np.testing.assert_allclose(reader.timestamps, stamps, rtol=0, atol=1e-6)
    reader = ImageFolderReader(tmp_path / "named", W, H, calib=calib, rate=10.0)
    assert [p.name for p in reader.paths] == ["img_1.bmp", "img_2.jpeg", "img_10.jpg"]
    np.testing.assert_allclose(reader.timestamps, [0.0, 0.1, 0.2])
    assert reader.frame_rate() == pytest.approx(10.0) and reader.frame_rate(2) == pytest.approx(5.0)
    assert reader.frame_rate(3) is None  # one frame: no step
    check_intrinsics(reader.intrinsics, (25.0, 25.0, 15.5, 11.5))
    means = [f.image.mean() for f in reader]
    assert means == sorted(means, reverse=True)  # img_1 was written last, brightest


def test_image_folder_needs_calib_and_frames(tmp_path: Path) -> None:
    write_folder(tmp_path / "seq", ["a.png", "b.png"])
    with pytest.raises(MgslamError, match="--calib"):
        open_sequence(tmp_path / "seq")
    (tmp_path / "empty").mkdir()
    (tmp_path / "calib.txt").write_text("50 50 31.5 23.5\n")
    with pytest.raises(MgslamError, match="no frames"):
        open_sequence(tmp_path / "empty", kind="images", calib=tmp_path / "calib.txt")


def test_image_folder_gt_argument(tmp_path: Path) -> None:
    write_folder(tmp_path / "seq", [f"{i:04d}.png" for i in range(3)])
    (tmp_path / "calib.txt").write_text("50 50 31.5 23.5\n")
    rng = np.random.default_rng(2)
    poses = np.stack([random_pose(rng) for _ in range(2)])
    write_tum(tmp_path / "gt.txt", Trajectory(np.array([0.0, 1 / 30 + 0.01]), poses))
    reader = open_sequence(tmp_path / "seq", calib=tmp_path / "calib.txt", gt=tmp_path / "gt.txt")
    gt = reader.gt_poses
    np.testing.assert_allclose(gt[0], poses[0], atol=1e-8)
    np.testing.assert_allclose(gt[1], poses[1], atol=1e-8)
    assert gt[2] is None


def test_video(tmp_path: Path) -> None:
    path = tmp_path / "clip.avi"
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), 10.0, (RAW_W, RAW_H))
    assert writer.isOpened()
    for k in range(5):
        writer.write(textured(k, offset=40 * k))
    writer.release()
    assert detect_kind(path) == "video"
    with pytest.raises(MgslamError, match="--calib"):
        open_sequence(path)
    calib = tmp_path / "calib.txt"
    calib.write_text("50 50 31.5 23.5\n")
    reader = open_sequence(path, width=W, height=H, calib=calib)
    assert isinstance(reader, VideoReader) and reader.kind == "video" and reader.name == "clip"
    assert len(reader) == 5
    check_intrinsics(reader.intrinsics, (25.0, 25.0, 15.5, 11.5))
    frames = list(reader)
    assert len(frames) == 5
    np.testing.assert_allclose([f.timestamp for f in frames], np.arange(5) / 10.0)
    assert all(f.image.shape == (H, W, 3) for f in frames)
    means = [f.image.mean() for f in frames]
    assert means == sorted(means)
    (tmp_path / "broken.mp4").write_bytes(b"not a video at all")
    with pytest.raises(MgslamError, match=r"broken\.mp4"):
        open_sequence(tmp_path / "broken.mp4", calib=calib)


# --- undistortion -----------------------------------------------------------------------------


def test_undistortion_matches_opencv(tmp_path: Path) -> None:
    image = textured(4)
    write_folder(tmp_path / "seq", [])
    write_image(tmp_path / "seq" / "0.png", image)
    calib = tmp_path / "calib.txt"
    calib.write_text("40 41 31.5 23.5 -0.3 0.08 0.001 -0.001\n")
    reader = ImageFolderReader(tmp_path / "seq", RAW_W, RAW_H, calib=calib)
    output = next(iter(reader)).image
    k = reader.raw_intrinsics.K
    expected = cv2.undistort(image[:, :, ::-1].copy(), k, np.array([-0.3, 0.08, 0.001, -0.001]))
    diff = np.abs(output.astype(float) - expected.astype(float))
    assert diff.mean() < 1.0
    assert np.abs(output.astype(float) - image[:, :, ::-1]).mean() > 5.0


def test_undistortion_straightens_lines(tmp_path: Path) -> None:
    width, height, row = 160, 120, 20.0
    k = np.array([[100.0, 0, 79.5], [0, 100.0, 59.5], [0, 0, 1]])
    dist = np.array([-0.35, 0.1, 0.0, 0.0])
    u, v = np.meshgrid(np.arange(width, dtype=np.float64), np.arange(height, dtype=np.float64))
    pixels = np.stack([u.ravel(), v.ravel()], axis=1).reshape(-1, 1, 2)
    ideal = cv2.undistortPoints(pixels, k, dist, P=k).reshape(height, width, 2)
    # a dark horizontal line at y = 20 in the undistorted image, rendered through the lens
    grey = 230 - 200 * np.exp(-((ideal[..., 1] - row) ** 2) / 2.0)
    write_image(tmp_path / "seq" / "0.png", np.clip(grey, 0, 255).astype(np.uint8))
    calib = tmp_path / "calib.txt"
    calib.write_text("100 100 79.5 59.5 -0.35 0.1 0 0\n")
    reader = ImageFolderReader(tmp_path / "seq", width, height, calib=calib)
    output = next(iter(reader)).image[:, :, 0].astype(np.float64)
    raw = grey

    def line_rows(image: np.ndarray) -> np.ndarray:
        band = 230 - image[5:45, 20:140]
        rows = np.arange(5, 45)[:, None]
        return (band * rows).sum(axis=0) / band.sum(axis=0)

    curved, straight = line_rows(raw), line_rows(output)
    assert np.ptp(curved) > 3.0  # the lens bends the line by several pixels
    assert np.ptp(straight) < 0.3
    assert np.abs(straight - row).max() < 0.3


# --- detection and dispatch -------------------------------------------------------------------


def test_detect_errors(tmp_path: Path) -> None:
    with pytest.raises(MgslamError, match="no such file or directory"):
        detect_kind(tmp_path / "absent")
    with pytest.raises(MgslamError, match="no such file or directory"):
        open_sequence(tmp_path / "absent", kind="tum")
    (tmp_path / "empty").mkdir()
    with pytest.raises(MgslamError) as info:
        detect_kind(tmp_path / "empty")
    assert "empty folder" in str(info.value)
    for kind in ("tum", "euroc", "replica", "scannet", "images", "video"):
        assert kind in str(info.value)
    (tmp_path / "other").mkdir()
    (tmp_path / "other" / "notes.txt").write_text("hello\n")
    with pytest.raises(MgslamError, match="unknown dataset layout.*rgb.txt"):
        detect_kind(tmp_path / "other")
    with pytest.raises(MgslamError, match="known layouts"):
        detect_kind(tmp_path / "other" / "notes.txt")


def test_detect_tum_and_kind_override(tmp_path: Path) -> None:
    root = tmp_path / "rgbd_dataset_freiburg2_desk"
    make_tum(root)
    assert detect_kind(root) == "tum"
    with pytest.raises(MgslamError, match="unknown dataset kind 'nuscenes'.*tum, euroc"):
        open_sequence(root, kind="nuscenes")
    calib = tmp_path / "calib.txt"
    calib.write_text("50 50 31.5 23.5\n")
    reader = open_sequence(root / "rgb", kind="images", calib=calib, width=W, height=H)
    assert isinstance(reader, ImageFolderReader) and len(reader) == 4
    with pytest.raises(MgslamError, match="rgb.txt"):
        open_sequence(root / "rgb", kind="tum")


def test_presets() -> None:
    assert DATASET_KINDS == ("tum", "euroc", "replica", "scannet", "kitti", "images", "video")
    assert [preset_for(k) for k in DATASET_KINDS] == [
        "tum",
        "euroc",
        "replica",
        "scannet",
        "kitti",
        "default",
        "default",
    ]
    with pytest.raises(MgslamError, match="unknown dataset kind"):
        preset_for("nuscenes")


def test_prefetcher_keeps_order_and_raises_where_the_reader_failed() -> None:
    from mgslam.data.prefetch import Prefetcher

    def source():
        yield from range(5)
        raise ValueError("frame 5 is corrupt")

    items = Prefetcher(source(), depth=2)
    assert [next(items) for _ in range(5)] == [0, 1, 2, 3, 4]
    with pytest.raises(ValueError, match="frame 5"):
        next(items)
    with pytest.raises(StopIteration):
        next(items)
    assert list(Prefetcher(iter(range(100)), depth=3)) == list(range(100))
    stopped = Prefetcher(iter(range(10**9)), depth=2)
    assert next(stopped) == 0
    stopped.close()
    stopped._thread.join(timeout=5)
    assert not stopped._thread.is_alive()


def test_prefetcher_starts_no_read_while_held_unless_the_consumer_waits() -> None:
    from mgslam.data.prefetch import Prefetcher

    pulled: list[int] = []

    def source():
        for i in range(10):
            pulled.append(i)
            yield i

    items = Prefetcher(source(), depth=2)
    time.sleep(0.3)  # two items queued, a third waiting for room
    assert pulled == [0, 1, 2]
    items.hold()
    assert next(items) == 0  # room for the third; no fourth read while held
    time.sleep(0.3)
    assert pulled == [0, 1, 2]
    items.release()
    time.sleep(0.3)
    assert pulled == [0, 1, 2, 3]
    items.hold()  # a consumer waiting on an empty queue releases the reader: no deadlock
    assert list(items) == list(range(1, 10))


@pytest.mark.parametrize("layout", ["bgr", "bgra", "grey", "grey16", "bgr16"])
def test_load_rgb_gives_rgb_uint8_for_every_png_layout(tmp_path: Path, layout: str) -> None:
    bgr = np.random.default_rng(0).integers(0, 256, (5, 7, 3), dtype=np.uint8)
    image = {
        "bgr": bgr,
        "bgra": np.dstack([bgr, np.full((5, 7), 9, np.uint8)]),
        "grey": bgr[:, :, 0],
        "grey16": bgr[:, :, 0].astype(np.uint16) * 256,
        "bgr16": bgr.astype(np.uint16) * 256,
    }[layout]
    path = tmp_path / f"{layout}.png"
    assert cv2.imwrite(str(path), image)
    expected = bgr[:, :, ::-1] if image.ndim == 3 else np.repeat(bgr[:, :, :1], 3, axis=2)
    rgb = load_rgb(path)
    assert rgb.dtype == np.uint8 and rgb.flags.c_contiguous
    np.testing.assert_array_equal(rgb, expected)
