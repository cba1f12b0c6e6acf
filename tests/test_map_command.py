"""``mgslam map`` (a finished run's map refined) and ``mgslam eval-map --sheet``."""

from __future__ import annotations

import csv
import json
import shutil
from pathlib import Path

import cv2
import pytest

from mgslam.cli.main import main
from mgslam.trajectory import read_tum

STEPS = ["--steps", "4", "--quiet", "--held-out", "2"]
FAST = ["--set", "mapping.final_downscale=4", "--set", "mapping.seed_stride=16"]
CAMERAS = ["--set", "mapping.exposure=channel", "--set", "mapping.refine_poses=true"]


def reopenable_copy(synthetic_run_dir: Path, dest: Path) -> Path:
    """A copy of the conftest run whose input is a TUM-layout folder of its frames."""
    run = dest / "run"
    shutil.copytree(synthetic_run_dir, run)
    frames = dest / "frames"
    (frames / "rgb").mkdir(parents=True)
    stamps = read_tum(run / "trajectory.tum").timestamps
    lines = []
    for i, png in enumerate(sorted((synthetic_run_dir.parent / "rgb").glob("*.png"))):
        shutil.copy(png, frames / "rgb" / png.name)
        lines.append(f"{stamps[i]:.6f} rgb/{png.name}")
    (frames / "rgb.txt").write_text("\n".join(lines) + "\n")
    summary = json.loads((run / "summary.json").read_text())
    fx, fy, cx, cy = summary["input"]["intrinsics"]
    (frames / "calibration.txt").write_text(f"{fx} {fy} {cx} {cy}\n")
    summary["input"].update(path=str(frames), kind="tum", calib=None)
    (run / "summary.json").write_text(json.dumps(summary))
    return run


@pytest.fixture(scope="module")
def refined_run(synthetic_run_dir: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The conftest run (tracking only) with a map built from its patches by ``mgslam map``."""
    run = reopenable_copy(synthetic_run_dir, tmp_path_factory.mktemp("map"))
    assert main(["map", str(run), *STEPS, *FAST, *CAMERAS]) == 0
    return run


def test_map_from_scratch_writes_every_output(refined_run: Path) -> None:
    for name in (
        "map.ply",
        "keyframes_refined.tum",
        "exposure.json",
        "map_refinement.csv",
        "map_refinement.png",
    ):
        assert (refined_run / name).is_file(), name
    summary = json.loads((refined_run / "summary.json").read_text())
    record = summary["map_refinement"]
    assert record["from_scratch"] and record["steps"] == 4
    assert record["held_out_frames"] == 2
    assert record["held_out_psnr_after"] is not None
    assert set(record["density"]) >= {"cloned", "split", "pruned_cap"}
    rows = list(csv.reader((refined_run / "map_refinement.csv").open()))
    assert rows[0][0] == "step" and [r[0] for r in rows[1:]] == ["0", "1", "2", "3", "4"]
    assert rows[-1][3] != ""  # the last step is checked on the held-out frames
    assert cv2.imread(str(refined_run / "map_refinement.png")) is not None


def test_map_refines_an_existing_map_and_keeps_it_on_failure(
    refined_run: Path, tmp_path: Path
) -> None:
    run = tmp_path / "run"
    shutil.copytree(refined_run, run)
    before = (run / "map.ply").read_bytes()
    cap = ["--set", "mapping.max_gaussians=50"]
    assert main(["map", str(run), *STEPS, *FAST, *CAMERAS, *cap]) == 0
    summary = json.loads((run / "summary.json").read_text())
    assert not summary["map_refinement"]["from_scratch"]
    assert summary["map_refinement"]["gaussians"] <= 50  # the cap holds
    assert (run / "map.ply").read_bytes() != before
    # the input frames gone: one line, the map left as it was
    kept = (run / "map.ply").read_bytes()
    summary["input"]["path"] = str(tmp_path / "gone")
    (run / "summary.json").write_text(json.dumps(summary))
    assert main(["map", str(run), *STEPS]) == 2
    assert (run / "map.ply").read_bytes() == kept


def test_map_bad_folders_and_options(
    tmp_path: Path, synthetic_run_dir: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    assert main(["map", str(tmp_path / "missing"), *STEPS]) == 2
    assert "no such run folder" in capsys.readouterr().err
    (tmp_path / "empty").mkdir()
    assert main(["map", str(tmp_path / "empty"), *STEPS]) == 2
    assert "no summary.json" in capsys.readouterr().err
    run = reopenable_copy(synthetic_run_dir, tmp_path)
    (run / "keyframes.tum").unlink()
    assert main(["map", str(run), *STEPS]) == 2
    err = capsys.readouterr().err
    assert "no keyframes.tum" in err and err.count("\n") == 1
    assert main(["map", str(synthetic_run_dir), "--set", "frontend.iterations=2"]) == 2
    assert "only mapping.* keys" in capsys.readouterr().err
    assert main(["map", str(synthetic_run_dir), "--set", "mapping.exposure=sometimes"]) == 2
    with pytest.raises(SystemExit) as stop:
        main(["map", str(synthetic_run_dir), "--steps", "3", "--minutes", "1"])
    assert stop.value.code == 2


def test_eval_map_sheet_and_camera_model(
    refined_run: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    sheet = tmp_path / "sheet.png"
    out = tmp_path / "m.json"
    args = ["eval-map", str(refined_run), "--every", "4", "--no-lpips", "--json", str(out)]
    assert main([*args, "--sheet", str(sheet)]) == 0
    printed = capsys.readouterr().out
    assert "exposure: the nearest keyframe's" in printed
    image = cv2.imread(str(sheet))
    assert image is not None and image.shape[1] == 3 * 320  # input | render | error
    assert image.shape[0] % 240 == 0 and image.shape[0] >= 240
    result = json.loads(out.read_text())
    assert result["poses"].startswith("tracked, moved")
    assert result["non_keyframes"]["psnr"] > 10


def test_map_is_refused_while_another_process_writes_the_run(
    refined_run: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    from mgslam.locks import file_lock

    before = (refined_run / "map.ply").read_bytes()
    with file_lock(refined_run.parent / f".{refined_run.name}.lock", wait=False):
        assert main(["map", str(refined_run), *STEPS]) == 2
    assert "being written by another mgslam run" in capsys.readouterr().err
    assert (refined_run / "map.ply").read_bytes() == before
