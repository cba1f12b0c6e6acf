"""Benchmark harness: sequence preparation, the table, and executors that agree."""

from __future__ import annotations

import importlib.util
import sys
from pathlib import Path

import numpy as np
import pytest
from shared_data import SHARED_DATA

from mgslam.bench.benchmark import (
    SequenceSpec,
    TrialSpec,
    default_sequences,
    prepare_sequences,
    run_trials,
)
from mgslam.bench.summary import format_table, summarize
from mgslam.data.synthetic import camera_path, render_sequence
from mgslam.data.synthetic_cache import sequence_complete
from mgslam.errors import MgslamError
from mgslam.trajectory import write_tum

TOOLS = Path(__file__).resolve().parents[1] / "tools"
SHARED = SHARED_DATA


@pytest.fixture(scope="module")
def tiny(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """12 frames at 320x240 along the start of the loop room's lap (5 Hz)."""
    folder = tmp_path_factory.mktemp("bench")
    source = folder / "loop-start.txt"
    write_tum(source, camera_path("loop", 400, 15.0, 0).subset(np.arange(37)))
    return render_sequence(folder / "seq", source, 12, 5.0, 0, 320, 240, progress=False)


def _record(sequence: str, system: str, trial: int, **figures) -> dict:
    return {"sequence": sequence, "system": system, "trial": trial, "error": None} | figures


def test_table_has_one_row_per_sequence_and_system() -> None:
    records = [
        _record(
            "room",
            "ours",
            0,
            ate=0.02,
            time_s=10.0,
            fps=5.0,
            stages_ms={"flow": 30.0},
            correction_median_s=0.5,
            correction_max_s=0.9,
        ),
        _record(
            "room",
            "ours",
            1,
            ate=0.04,
            time_s=12.0,
            fps=4.0,
            stages_ms={"flow": 50.0},
            correction_median_s=0.7,
            correction_max_s=1.3,
        ),
        _record("room", "ours", 2, ate=None, error="boom"),
        _record("room", "ours-noloop", 0, ate=0.05, time_s=9.0, fps=6.0, backend_ms=12.0),
        _record("room", "orb-vo", 0, ate=0.06, time_s=2.0, registered=58, frames=60, fps=30.0),
        _record("room", "colmap", 0, ate=0.01, time_s=22.0),
        _record("hall", "orb-vo", 0, ate=None, time_s=1.0),
    ]
    rows = summarize(records)
    assert [(r["sequence"], r["system"]) for r in rows] == [
        ("room", "ours"),
        ("room", "orb-vo"),
        ("room", "colmap"),
        ("hall", "orb-vo"),
    ]
    ours, orb, colmap, hall = rows
    assert ours["ate"] == pytest.approx(0.03) and ours["ate_noloop"] == 0.05
    assert ours["failed"] == 1 and ours["stages_ms"] == {"flow": 40.0}
    # odometry against ours without loop closure, COLMAP (global) against ours with it
    assert orb["ate_ratio"] == pytest.approx(0.05 / 0.06) and orb["time_ratio"] == 4.5
    assert colmap["ate_ratio"] == pytest.approx(3.0) and "ate_ratio" not in hall
    table = format_table(rows).splitlines()
    assert len(table) == 2 + 4 and table[0].startswith("| sequence | system |")
    cells = [c.strip() for c in table[2].strip("|").split("|")]
    assert cells[:4] == ["room", "ours (1 failed)", "0.0300", "0.0500"]
    assert cells[4] == "-"  # no PSNR: mapping figures absent
    assert cells[6:9] == ["4.50", "6.00", "-"]  # FPS with and without loop closure
    assert cells[9] == "0.60 / 1.10"  # loop correction: median / max, medians over trials
    assert cells[11] == "flow 40"
    orb_cells = [c.strip() for c in table[3].strip("|").split("|")]
    assert orb_cells[2:4] == ["-", "0.0600"] and orb_cells[6:8] == ["-", "30.00"]
    hall_cells = [c.strip() for c in table[5].strip("|").split("|")]
    assert hall_cells[3] == "-" and hall_cells[-1] == "-"


def test_process_pool_gives_the_serial_numbers(tiny: Path) -> None:
    # COLMAP on every other frame: on 3 or 4 images it registered none in 1 of 7 and 6 of 7
    # renders with +-1 grey level on 2 % of the pixels (another CPU's rounding); on 6, all
    specs = [
        TrialSpec("tiny", str(tiny), "orb-vo", 0, 0, 320, 240),
        TrialSpec(
            "tiny", str(tiny), "colmap", 0, 0, 320, 240, colmap_stride=2, colmap_features=512
        ),
    ]
    serial = run_trials(specs, executor="serial", progress=False)
    pooled = run_trials(specs, jobs=2, executor="process", progress=False)
    for a, b in zip(serial, pooled, strict=True):
        assert a["error"] is None and b["error"] is None, (a, b)
        assert (a["system"], a["trial"]) == (b["system"], b["trial"])
        assert a["ate"] == b["ate"] and a["registered"] == b["registered"]
        assert a["ate"] < 0.1  # sane: the path is about 0.9 m long (ORB VO 0.025-0.055 m)
        assert b["peak_memory_mb"] > 0
    assert serial[0]["frames"] == 12 and serial[1]["images"] == 6


def test_failed_trial_is_a_record_not_an_exception(tiny: Path) -> None:
    bad = TrialSpec("tiny", str(tiny / "missing"), "orb-vo", 0, 0, 320, 240)
    (record,) = run_trials([bad], executor="serial", progress=False)
    assert record["error"] and "missing" in record["error"]
    with pytest.raises(MgslamError):
        run_trials([bad], executor="nope", progress=False)


def test_sequences_are_cut_and_cached(tmp_path: Path) -> None:
    specs = [SequenceSpec("room", "loop", 400), SequenceSpec("laps", "loop", 40, laps=2)]
    folders = prepare_sequences(specs, tmp_path, 64, 48, max_frames=6, progress=False)
    for folder in folders.values():
        assert sequence_complete(folder) and len(list((folder / "rgb").iterdir())) == 6
    stamp = (folders["room"] / "synthetic.json").stat().st_mtime_ns
    again = prepare_sequences(specs, tmp_path, 64, 48, max_frames=6, progress=False)
    assert again == folders and (again["room"] / "synthetic.json").stat().st_mtime_ns == stamp
    with pytest.raises(MgslamError, match="missing"):
        prepare_sequences([SequenceSpec("x", str(tmp_path / "none.txt"), 10)], tmp_path, 64, 48)


def test_default_sequences_name_the_shared_trajectories(monkeypatch: pytest.MonkeyPatch) -> None:
    names = [s.name for s in default_sequences(SHARED)]
    assert names == ["loop-room", "tum-fr1-xyz", "euroc-v1_01", "long-loop"]
    monkeypatch.setenv("MGSLAM_DATA", str(SHARED))
    assert default_sequences() == default_sequences(SHARED)
    monkeypatch.delenv("MGSLAM_DATA")
    with pytest.raises(MgslamError, match=r"MGSLAM_DATA"):
        default_sequences()
    if not SHARED.is_dir():
        pytest.skip(f"reference data folder {SHARED} is absent")
    for spec in default_sequences(SHARED):
        if spec.path not in ("loop", "line"):
            assert Path(spec.path).is_file(), spec.path


@pytest.mark.skipif(importlib.util.find_spec("ray") is not None, reason="ray is installed")
def test_ray_missing_is_a_one_line_error(tiny: Path) -> None:
    spec = TrialSpec("tiny", str(tiny), "orb-vo", 0, 0, 320, 240)
    with pytest.raises(MgslamError, match=r"ray is not installed") as info:
        run_trials([spec], executor="ray", ray_address="auto", progress=False)
    assert "\n" not in str(info.value)


def test_cli_quick_configuration(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.syspath_prepend(str(TOOLS))
    sys.modules.pop("benchmark", None)
    import benchmark as tool  # tools/benchmark.py

    cfg = tool.config_from(tool.parse_args(["--quick", "--jobs", "2"]))
    assert (cfg.width, cfg.height, cfg.max_frames, cfg.trials, cfg.jobs) == (320, 240, 60, 1, 2)
    cfg = tool.config_from(tool.parse_args(["--size", "160x120", "--systems", "orb-vo"]))
    assert (cfg.width, cfg.height, cfg.trials, cfg.systems) == (160, 120, 5, ("orb-vo",))
    with pytest.raises(MgslamError, match="unknown sequence"):
        tool.config_from(tool.parse_args(["--sequences", "nowhere"]))
    assert tool.main(["--systems", "nobody", "--quiet"]) == 2
