"""The DSO adapter on canned peer output: result parsing, frame matching, its input files, failures.

No DSO build is needed: a stand-in ``dso_dataset`` (a small Python script) writes the kind of
``result.txt`` and log DSO writes.
"""

from __future__ import annotations

import stat
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest

from mgslam.bench.dso import (
    DsoError,
    crop_box,
    dso_binary,
    dso_trial,
    match_frames,
    read_result,
    run_dso,
    write_camera,
    write_inputs,
)
from mgslam.bench.summary import ODOMETRY, SYSTEMS
from mgslam.camera import Intrinsics
from mgslam.data.frame import Frame
from mgslam.errors import MgslamError
from mgslam.geometry import quat_to_rot
from mgslam.slam import peak_memory_mb
from mgslam.trajectory import Trajectory

# two lines as DSO's printResult writes them (setprecision 15, camera-to-world)
RESULT = (
    "1305031229.7123 0.01 -0.02 0.03 0 0 0 1\n"
    "1305031229.74418 0.0123456789012 0.5 -1 0.0998334166 0 0 0.995004165\n"
)


def _frames(n: int, width: int = 64, height: int = 44, t0: float = 100.0) -> list[Frame]:
    k = Intrinsics(50.0, 51.0, 31.5, 21.5, width, height)
    rng = np.random.default_rng(0)
    return [
        Frame(i, t0 + 0.1 * i, rng.integers(0, 255, (height, width, 3), dtype=np.uint8), k)
        for i in range(n)
    ]


def _fake_binary(tmp_path: Path, body: str) -> Path:
    """An executable stand-in for dso_dataset running ``body`` (Python; ``args`` parsed)."""
    path = tmp_path / "dso_dataset"
    path.write_text(
        f"#!{sys.executable}\n"
        "import sys, pathlib\n"
        "args = dict(a.split('=', 1) for a in sys.argv[1:])\n"
        "times = pathlib.Path(args['files']).parent / 'times.txt'\n"
        "stamps = [line.split()[1] for line in times.read_text().splitlines()]\n" + body
    )
    path.chmod(path.stat().st_mode | stat.S_IXUSR)
    return path


def test_read_result_parses_dso_lines(tmp_path):
    file = tmp_path / "result.txt"
    file.write_text(RESULT + "1305031229.8 nan -nan nan nan nan nan -nan\n")
    traj, dropped = read_result(file)
    assert len(traj) == 2 and dropped == 1
    np.testing.assert_allclose(traj.timestamps, [1305031229.7123, 1305031229.74418])
    np.testing.assert_allclose(traj.poses[1][:3, 3], [0.0123456789012, 0.5, -1])
    expected = quat_to_rot(np.array([0.0998334166, 0, 0, 0.995004165]))
    np.testing.assert_allclose(traj.poses[1][:3, :3], expected, atol=1e-9)
    np.testing.assert_allclose(traj.poses[0][:3, :3], np.eye(3))


def test_read_result_empty_and_missing(tmp_path):
    empty = tmp_path / "result.txt"
    empty.write_text("")
    assert len(read_result(empty)[0]) == 0
    with pytest.raises(DsoError, match="no result file"):
        read_result(tmp_path / "absent.txt")
    bad = tmp_path / "bad.txt"
    bad.write_text("1.0 2.0 3.0\n")
    with pytest.raises(MgslamError, match="expected 8 numbers"):
        read_result(bad)


def test_match_frames_by_timestamp():
    stamps = np.array([10.0, 10.1, 10.2, 10.3])
    poses = np.tile(np.eye(4), (3, 1, 1))
    poses[:, 0, 3] = [1, 2, 3]
    # 10.1 and 10.3 within the tolerance (DSO prints the stamps it read); 10.25 names no frame
    result = Trajectory(np.array([10.1000004, 10.25, 10.2999996]), poses)
    matched = match_frames(stamps, result)
    np.testing.assert_array_equal(matched.timestamps, [10.1, 10.3])
    np.testing.assert_array_equal(matched.poses[:, 0, 3], [1, 3])
    nothing = match_frames(stamps, Trajectory(np.zeros(0), np.zeros((0, 4, 4))))
    assert len(nothing) == 0


def test_write_camera_is_pinhole_at_the_exact_size(tmp_path):
    k = Intrinsics(517.3, 516.5, 318.6, 255.3, 640, 480)
    text = write_camera(tmp_path / "camera.txt", k).read_text().splitlines()
    assert text == [
        "Pinhole 517.300000 516.500000 318.600000 255.300000 0",
        "640 480",
        "none",
        "640 480",
    ]
    with pytest.raises(MgslamError, match="distortion"):
        write_camera(tmp_path / "c.txt", Intrinsics(1, 1, 0, 0, 8, 8, (0.1, 0, 0, 0)))


def test_crop_box_for_the_pyramid():
    assert crop_box(640, 480) == (0, 0, 640, 480)
    assert crop_box(1024, 310) == (0, 3, 1024, 304)
    assert crop_box(1024, 309) == (0, 2, 1024, 304)
    with pytest.raises(MgslamError):
        crop_box(6, 100)


def test_write_inputs_crops_and_shifts_the_principal_point(tmp_path):
    frames = _frames(3)
    given = write_inputs(frames, tmp_path)
    files = sorted(given.images.iterdir())
    assert [f.name for f in files] == ["000000.png", "000001.png", "000002.png"]
    image = cv2.imread(str(files[1]), cv2.IMREAD_UNCHANGED)
    assert image.shape == (40, 64)  # 44 rows cropped to 40, two off the top
    grey = cv2.cvtColor(frames[1].image, cv2.COLOR_RGB2GRAY)
    np.testing.assert_array_equal(image, grey[2:42])
    assert (given.intrinsics.cx, given.intrinsics.cy) == (31.5, 19.5)
    assert given.times.read_text().splitlines() == ["0 100.000000", "1 100.100000", "2 100.200000"]
    assert given.camera.read_text().splitlines()[1] == "64 40"


def test_missing_binary_is_one_clear_line(tmp_path, monkeypatch):
    monkeypatch.delenv("MGSLAM_DSO", raising=False)
    with pytest.raises(DsoError) as info:
        dso_binary(tmp_path / "nowhere" / "dso_dataset")
    message = str(info.value)
    assert "\n" not in message
    assert "DSO binary not found" in message and "build_dso.sh" in message
    record = dso_trial(_frames(3), None, binary=tmp_path / "nowhere")
    assert record["error"].startswith("DSO binary not found")


def test_run_dso_with_a_stand_in_binary(tmp_path):
    # poses frames 1..4 of 5 (the first lost to initialization) at half the scale of the truth
    body = (
        "out = open('result.txt', 'w')\n"
        "for i, t in enumerate(stamps[1:], 1):\n"
        "    out.write(f'{t} {0.5 * i} {0.05 * i * i} {0.02 * i ** 3} 0 0 0 1\\n')\n"
        "print('RESETTING!')\nprint('2.50ms per frame (multi core);')\n"
    )
    frames = _frames(5)
    poses = np.tile(np.eye(4), (5, 1, 1))
    poses[:, :3, 3] = [[i, 0.1 * i * i, 0.04 * i**3] for i in range(5)]
    gt = Trajectory(np.array([f.timestamp for f in frames]), poses)
    work = tmp_path / "work"
    result = run_dso(frames, binary=_fake_binary(tmp_path, body), work_dir=work)
    assert result.registered == 4 and result.frames == 5
    np.testing.assert_allclose(result.trajectory.timestamps, [100.1, 100.2, 100.3, 100.4])
    assert result.stats["resets"] == 1 and not result.stats["lost"]
    assert result.stats["dso_ms_per_frame"] == 2.5
    # the stand-in's own memory, not that of this process it was forked from
    assert 0 < result.stats["peak_memory_mb"] < peak_memory_mb()
    assert (work / "dso.log").is_file()
    record = dso_trial(frames, gt, binary=_fake_binary(tmp_path, body))
    assert record["registered"] == 4 and record["ate"] == pytest.approx(0.0, abs=1e-9)


def test_failures_carry_the_log_tail(tmp_path):
    crash = _fake_binary(tmp_path, "print('using pyramid levels 0 to 0')\nsys.exit(3)\n")
    with pytest.raises(DsoError, match=r"exit status 3") as info:
        run_dso(_frames(3), binary=crash)
    assert "pyramid levels" in info.value.log_tail
    empty = _fake_binary(tmp_path, "open('result.txt', 'w')\nprint('LOST!!')\n")
    record = dso_trial(_frames(3), None, binary=empty)
    assert record["error"] == "DSO posed no frame" and "LOST!!" in record["log_tail"]
    resets = _fake_binary(tmp_path, "open('result.txt', 'w')\nprint('RESETTING!')\n")
    with pytest.raises(DsoError, match=r"no frame \(1 resets: its initialization failed\)"):
        run_dso(_frames(3), binary=resets)
    slow = _fake_binary(tmp_path, "import time\ntime.sleep(30)\n")
    with pytest.raises(DsoError, match="timed out"):
        run_dso(_frames(3), binary=slow, timeout_s=0.5)


def test_dso_is_an_odometry_system_of_the_benchmark():
    assert "dso" in SYSTEMS and "dso" in ODOMETRY


def test_run_dso_tool_table(monkeypatch, tmp_path):
    monkeypatch.syspath_prepend(str(Path(__file__).resolve().parents[1] / "tools" / "peers"))
    sys.modules.pop("run_dso", None)
    import run_dso as tool  # tools/peers/run_dso.py

    ran = {"frames": 10, "size": [64, 40], "peak_memory_mb": 300.0, "fps": 9.0, "resets": 0}
    records = [
        {
            **ran,
            "sequence": "s",
            "trial": 0,
            "ate": 0.04,
            "registered": 8,
            "lost": True,
            "last_posed": 8,
        },
        {
            **ran,
            "sequence": "s",
            "trial": 1,
            "ate": None,
            "registered": 1,
            "lost": False,
            "last_posed": 9,
            "resets": 3,
        },
        {"sequence": "s", "trial": 2, "error": "DSO posed no frame", "frames": 10},
    ]
    rows = tool.table_rows(records)
    assert len(rows) == 4 and len(rows[0]) == len(tool.COLUMNS)
    assert rows[0][3:7] == [4.0, None, "8/10", 9.0] and rows[0][-1] == "track lost after frame 8"
    assert "initialization failed 3 times" in rows[1][-1]
    assert rows[2][-1] == "DSO posed no frame"
    assert rows[3][2:6] == ["median", 4.0, None, "4.5/10"] and rows[3][-1] == "1 of 3 failed"
    assert tool.main(["nowhere", "--binary", str(tmp_path / "none")]) == 1
