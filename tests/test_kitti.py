"""KITTI odometry reader: detection, calib.txt rows, timestamps, ground truth, aspect ratio and
bad input, on small synthetic layouts, and the real development clip where it is present."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest
from shared_data import SHARED_DATA

from mgslam.config import load_config
from mgslam.data.detect import DATASET_KINDS, detect_kind, open_sequence, preset_for
from mgslam.data.kitti import KittiReader, fitted_size, read_projection
from mgslam.errors import MgslamError
from mgslam.geometry import make_pose, quat_to_rot
from mgslam.trajectory import Trajectory, write_kitti, write_tum

REAL = SHARED_DATA / "real"
RAW_W, RAW_H = 124, 38  # KITTI's aspect ratio (1241x376), small
FX, FY, CX, CY = 70.0, 71.0, 61.5, 18.5
P0 = [FX, 0, CX, 0, 0, FY, CY, 0, 0, 0, 1, 0]
P1 = [FX, 0, CX, -FX * 0.54, 0, FY, CY, 0, 0, 0, 1, 0]
P2 = [80.0, 0, 60.0, 80.0 * 0.06, 0, 81.0, 19.0, 0, 0, 0, 1, 0]  # 6 cm left of camera 0
P3 = [80.0, 0, 60.0, -80.0 * 0.47, 0, 81.0, 19.0, 0, 0, 0, 1, 0]


def row(values: list[float]) -> str:
    return " ".join(f"{v:.12e}" for v in values)


def labelled_calib() -> str:
    rows = [f"P{k}: {row(p)}" for k, p in enumerate((P0, P1, P2, P3))]
    return "\n".join([*rows, "Tr: " + row([1, 0, 0, 0, 0, 1, 0, 0, 0, 0, 1, 0])]) + "\n"


def bare_calib() -> str:
    return "\n".join(row(p) for p in (P0, P1))  # like the clips: no label, no final newline


def poses(count: int, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    out = []
    for i in range(count):
        q = np.array([1.0, *(0.05 * rng.normal(size=3))])
        out.append(make_pose(quat_to_rot(q / np.linalg.norm(q)), [0.1 * i, 0.0, 1.2 * i]))
    return np.stack(out)


def make_kitti(
    root: Path,
    count: int = 4,
    folders: tuple[str, ...] = ("image_0",),
    calib: str | None = None,
    size: tuple[int, int] = (RAW_W, RAW_H),
) -> Path:
    """A KITTI sequence folder with ``count`` textured frames in each of ``folders``."""
    rng = np.random.default_rng(1)
    for folder in folders:
        (root / folder).mkdir(parents=True)
        for i in range(count):
            grey = rng.integers(0, 255, size=(size[1], size[0]), dtype=np.uint8)
            assert cv2.imwrite(str(root / folder / f"{i:06d}.png"), grey)
    (root / "calib.txt").write_text(labelled_calib() if calib is None else calib)
    return root


def write_poses(path: Path, values: np.ndarray) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    write_kitti(path, Trajectory(np.arange(len(values)), values))


# --- detection, calibration, timestamps ------------------------------------------------------


def test_detect_and_open_the_odometry_layout(tmp_path: Path) -> None:
    root = make_kitti(tmp_path / "dataset" / "sequences" / "05")
    assert "kitti" in DATASET_KINDS and detect_kind(root) == "kitti"
    assert preset_for("kitti") == "kitti"
    config = load_config("kitti")
    assert (config["data"]["width"], config["data"]["height"]) == (1024, 480)
    reader = open_sequence(root, width=64, height=48)
    assert isinstance(reader, KittiReader) and len(reader) == 4 and reader.name == "kitti-05"
    assert reader.images == root / "image_0"
    assert reader.ground_truth() is None and reader.gt_poses == [None] * 4
    frames = list(reader)
    assert [f.index for f in frames] == [0, 1, 2, 3]
    assert frames[0].image.shape == (20, 64, 3) and frames[0].image.dtype == np.uint8
    # without calib.txt the folder is no KITTI sequence, and the error lists the layout
    (root / "calib.txt").unlink()
    with pytest.raises(MgslamError, match="unknown dataset layout.*kitti \\(image_0/"):
        detect_kind(root)


def test_labelled_calib_picks_the_row_of_the_image_folder(tmp_path: Path) -> None:
    both = make_kitti(tmp_path / "both", folders=("image_0", "image_2"))
    reader = KittiReader(both, RAW_W, RAW_H)  # image_0 preferred
    assert reader.images.name == "image_0"
    assert reader.intrinsics.vector.tolist() == [FX, FY, CX, CY]
    colour = make_kitti(tmp_path / "colour", folders=("image_2",))
    reader = KittiReader(colour, RAW_W, RAW_H)
    assert reader.intrinsics.vector.tolist() == [80.0, 81.0, 60.0, 19.0]
    np.testing.assert_allclose(read_projection(colour / "calib.txt", "P3")[0, 3], -80.0 * 0.47)


def test_bare_calib_rows_are_p0_p1_in_order(tmp_path: Path) -> None:
    root = make_kitti(tmp_path / "kitti_clip", folders=("image_l",), calib=bare_calib())
    assert detect_kind(root) == "kitti"
    reader = open_sequence(root, width=RAW_W, height=RAW_H)
    assert reader.intrinsics.vector.tolist() == [FX, FY, CX, CY]
    assert reader.name == "kitti_clip"
    np.testing.assert_allclose(read_projection(root / "calib.txt", "P1")[0, 3], -FX * 0.54)
    with pytest.raises(MgslamError, match="calib.txt: no P2 row"):
        read_projection(root / "calib.txt", "P2")


def test_calib_option_replaces_calib_txt(tmp_path: Path) -> None:
    root = make_kitti(tmp_path / "seq")
    (root / "calib.txt").unlink()
    one_line = tmp_path / "camera.txt"
    one_line.write_text("50 52 60 18\n")
    reader = open_sequence(root, kind="kitti", width=RAW_W, height=RAW_H, calib=one_line)
    assert reader.intrinsics.vector.tolist() == [50.0, 52.0, 60.0, 18.0]
    with pytest.raises(MgslamError, match="calib.txt: no such calibration file"):
        open_sequence(root, kind="kitti")


def test_times_txt_else_10_hz(tmp_path: Path) -> None:
    root = make_kitti(tmp_path / "seq")
    np.testing.assert_allclose(KittiReader(root).timestamps, [0.0, 0.1, 0.2, 0.3])
    np.testing.assert_allclose(KittiReader(root, rate=20.0).timestamps, [0, 0.05, 0.1, 0.15])
    (root / "times.txt").write_text("0.000000e+00\n1.036594e-01\n2.072694e-01\n3.109060e-01\n")
    reader = KittiReader(root)
    np.testing.assert_allclose(reader.timestamps, [0.0, 0.1036594, 0.2072694, 0.3109060])
    assert [f.timestamp for f in reader] == reader.timestamps.tolist()


# --- ground truth ----------------------------------------------------------------------------


def test_ground_truth_from_poses_folder_or_beside_the_images(tmp_path: Path) -> None:
    root = make_kitti(tmp_path / "dataset" / "sequences" / "00")
    (root / "times.txt").write_text("0\n0.11\n0.2\n0.31\n")
    official = poses(4, seed=2)
    write_poses(tmp_path / "dataset" / "poses" / "00.txt", official)
    reader = KittiReader(root)
    truth = reader.ground_truth()
    assert truth is not None
    np.testing.assert_allclose(truth.timestamps, [0, 0.11, 0.2, 0.31])
    np.testing.assert_allclose(truth.poses, official, atol=1e-8)
    for frame, pose in zip(reader, official, strict=True):
        np.testing.assert_allclose(frame.gt_pose, pose, atol=1e-8)
    beside = poses(4, seed=3)  # a poses.txt in the sequence folder wins
    write_poses(root / "poses.txt", beside)
    np.testing.assert_allclose(KittiReader(root).ground_truth().poses, beside, atol=1e-8)


def test_image_2_ground_truth_moves_to_camera_2(tmp_path: Path) -> None:
    root = make_kitti(tmp_path / "seq", folders=("image_2",))
    camera0 = poses(4)
    write_poses(root / "poses.txt", camera0)
    truth = KittiReader(root).ground_truth()
    offset = np.eye(4)
    offset[0, 3] = -0.06  # camera 2 is 6 cm left of camera 0, same rotation
    np.testing.assert_allclose(truth.poses, camera0 @ offset, atol=1e-8)


def test_gt_option_kitti_rows_by_index_other_formats_by_time(tmp_path: Path) -> None:
    root = make_kitti(tmp_path / "seq")
    values = poses(4, seed=4)
    write_poses(tmp_path / "gt_kitti.txt", values)
    reader = open_sequence(root, kind="kitti", gt=tmp_path / "gt_kitti.txt")
    np.testing.assert_allclose(reader.ground_truth().timestamps, [0, 0.1, 0.2, 0.3])
    np.testing.assert_allclose(reader.gt_poses[3], values[3], atol=1e-8)
    write_tum(tmp_path / "gt.tum", Trajectory([0.1, 0.3], values[:2]))
    reader = open_sequence(root, kind="kitti", gt=tmp_path / "gt.tum")
    assert reader.gt_poses[0] is None and reader.gt_poses[2] is None
    np.testing.assert_allclose(reader.gt_poses[1], values[0], atol=1e-6)
    np.testing.assert_allclose(reader.gt_poses[3], values[1], atol=1e-6)


# --- aspect ratio ----------------------------------------------------------------------------


def test_frames_keep_their_aspect_ratio(tmp_path: Path) -> None:
    root = make_kitti(tmp_path / "seq", size=(1241, 376), count=2)
    reader = KittiReader(root, 1024, 480)
    assert (reader.width, reader.height) == (1024, 310)
    intr = reader.intrinsics
    assert (intr.width, intr.height) == (1024, 310)
    np.testing.assert_allclose(intr.fx, FX * 1024 / 1241)
    np.testing.assert_allclose(intr.fy, FY * 310 / 376)
    np.testing.assert_allclose(intr.cx, (CX + 0.5) * 1024 / 1241 - 0.5)
    assert next(iter(reader)).image.shape == (310, 1024, 3)
    assert KittiReader(root, 640, 480).intrinsics.height == 194
    assert KittiReader(root, 2000, 240).intrinsics.width == 792  # the height limits
    # a fitted size given again (mgslam eval-map reopens at the run's size) comes back unchanged
    for width, height in ((1241, 376), (1226, 370)):
        for box in ((1024, 480), (640, 480), (2000, 240), (100, 1000)):
            fitted = fitted_size(width, height, *box)
            assert fitted_size(width, height, *fitted) == fitted
            assert fitted[0] <= box[0] and fitted[1] <= box[1]
            assert abs(fitted[0] / fitted[1] / (width / height) - 1) < 0.02


# --- bad input -------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("calib", "line", "message"),
    [
        ("P0: 1 2 3\n", 1, "malformed P0 row: expected 12 numbers"),
        (f"1 2 3\n{row(P0)}\n", 1, "malformed calibration row: expected 12 numbers"),
        ("P0: " + row(P0).replace("7.0", "x7.0", 1) + "\n", 1, "malformed P0 row: not a number"),
        ("P0: " + row([FX, 0, CX, 0, 0, FY, CY, 0, 0.1, 0, 1, 0]) + "\n", 1, "not a rectified"),
        ("P0: " + row([-FX, 0, CX, 0, 0, FY, CY, 0, 0, 0, 1, 0]) + "\n", 1, "must be positive"),
        ("P0: " + row([np.nan, 0, CX, 0, 0, FY, CY, 0, 0, 0, 1, 0]) + "\n", 1, "non-finite"),
    ],
)
def test_bad_calib_rows(tmp_path: Path, calib: str, line: int, message: str) -> None:
    root = make_kitti(tmp_path / "seq", count=1, calib=calib)
    with pytest.raises(MgslamError, match=message) as info:
        KittiReader(root)
    assert str(info.value).startswith(f"{root / 'calib.txt'}:{line}: ")
    assert "\n" not in str(info.value)


def test_missing_folders_and_images(tmp_path: Path) -> None:
    with pytest.raises(MgslamError, match="no such file or directory"):
        open_sequence(tmp_path / "absent", kind="kitti")
    (tmp_path / "dataset" / "sequences").mkdir(parents=True)
    with pytest.raises(MgslamError, match="no image_0/, image_l/, image_2/ folder; pass one"):
        open_sequence(tmp_path / "dataset", kind="kitti")
    (tmp_path / "empty" / "image_0").mkdir(parents=True)
    with pytest.raises(MgslamError, match="image_0: no frames"):
        KittiReader(tmp_path / "empty")


def test_unreadable_images(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    root = make_kitti(tmp_path / "seq")
    (root / "image_0" / "000002.png").write_bytes(b"not a png")
    reader = KittiReader(root)
    assert [f.index for f in reader] == [0, 1, 3] and reader.skipped == [2]
    assert "skipping frame 2" in capsys.readouterr().err
    (root / "image_0" / "000000.png").write_bytes(b"")  # the first: skipped like the others
    reader = KittiReader(root)
    assert [f.index for f in reader] == [1, 3] and reader.skipped == [0, 2]
    assert "000000.png: unreadable or corrupt image" in reader.skip_reasons[0]
    (root / "image_0" / "000001.png").write_bytes(b"")
    (root / "image_0" / "000003.png").write_bytes(b"")
    with pytest.raises(MgslamError, match="000000.png: none of the first 4 frames reads whole"):
        KittiReader(root)


def test_count_mismatches_and_bad_times(tmp_path: Path) -> None:
    root = make_kitti(tmp_path / "seq")
    write_poses(root / "poses.txt", poses(3))
    with pytest.raises(MgslamError, match="poses.txt: 3 poses for 4 frames"):
        KittiReader(root)
    (root / "poses.txt").write_text("1 0 0 0 0 1 0 0 0 0 1\n")
    with pytest.raises(MgslamError, match="poses.txt:1: expected 12 numbers"):
        KittiReader(root)
    (root / "poses.txt").unlink()
    (root / "times.txt").write_text("0\n0.1\n0.2\n")
    with pytest.raises(MgslamError, match="times.txt: 3 timestamps for 4 frames"):
        KittiReader(root)
    (root / "times.txt").write_text("0\n0.1\n0.1\n0.3\n")
    with pytest.raises(MgslamError, match="times.txt:3: timestamps are not strictly increasing"):
        KittiReader(root)
    (root / "times.txt").write_text("0\n0.1\nnext\n0.3\n")
    with pytest.raises(MgslamError, match="times.txt:3: expected one timestamp"):
        KittiReader(root)
    (root / "times.txt").unlink()
    other = make_kitti(tmp_path / "other", count=1, size=(RAW_W + 2, RAW_H))
    (root / "image_0" / "000004.png").write_bytes((other / "image_0" / "000000.png").read_bytes())
    reader = KittiReader(root)
    assert 4 not in [f.index for f in reader]
    assert "000004.png: image is 126x38, expected 124x38" in reader.skip_reasons[4]


# --- the real development clip ---------------------------------------------------------------


def test_real_kitti_clip() -> None:
    clip = REAL / "kitti_clip1"
    if not clip.is_dir():
        pytest.skip(f"the real KITTI clip {clip} is absent (set MGSLAM_DATA)")
    assert detect_kind(clip) == "kitti"
    reader = open_sequence(clip, width=1024, height=480)
    assert len(reader) == 51 and reader.images.name == "image_l"
    intr = reader.intrinsics
    assert (intr.width, intr.height) == (1024, 309)
    np.testing.assert_allclose(intr.fx, 707.0912 * 1024 / 1226)
    np.testing.assert_allclose(reader.timestamps[[0, 50]], [0.0, 5.0])
    truth = reader.ground_truth()
    assert truth is not None and len(truth) == 51
    np.testing.assert_allclose(truth.timestamps, reader.timestamps)
    assert 55.0 < truth.path_length() < 65.0  # 60 m of nearly straight driving
    frame = next(iter(reader))
    assert frame.image.shape == (309, 1024, 3)
    np.testing.assert_allclose(frame.gt_pose, truth.poses[0])
