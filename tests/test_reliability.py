"""Reliability: bad input to every command, a corrupt frame, tracking failures, crash safety,
reproducibility. The cases live in tests/reliability_cases.py (tools/robustness.py prints them
as a table); each is one test here.

Existing tests that cover a case at the library level (kept, not repeated; the CLI tests below add
the command-line contract: exit status 2 and exactly one stderr line naming the file):

| case                                        | existing test                                      |
|---------------------------------------------|----------------------------------------------------|
| nonexistent path, empty folder, layouts     | test_readers.py::test_detect_errors                |
| empty rgb.txt                               | test_readers.py::test_tum_empty_sequence           |
| corrupt frame inside a sequence is skipped  | test_readers.py::test_iteration_is_lazy_and_corrup |
| image of changing size                      | test_readers.py::test_image_of_other_size_fails_on |
| non-monotonic / duplicated timestamps       | test_readers.py::test_tum_rgb_txt_bad_lines,       |
|                                             | test_euroc_csv_errors                              |
| malformed calibration                       | test_readers.py::test_read_calib_malformed         |
| malformed / empty trajectory files          | test_trajectory_io.py::test_malformed_lines_name_. |
|                                             | test_missing_and_empty_files, test_cli_eval_malfor |
| corrupt video                               | test_readers.py::test_video                        |
| synth: non-empty / bad numbers              | test_synthetic.py::test_bad_input_and_existing_fol |
| snapshot errors                             | test_inspect.py::test_load_snapshot_errors_name_th |
| export of a missing run                     | test_export.py::test_export_of_a_missing_run       |
| stationary start (real EuRoC snippet)       | test_tracking.py::test_euroc_still_camera_does_not |
| bad CLIP settings                           | test_loop.py::test_bad_clip_settings_are_user_erro |
"""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import reliability_cases as rb

from mgslam.eval.metrics import ate


@pytest.fixture(scope="module")
def inputs(tmp_path_factory: pytest.TempPathFactory):
    """Input files under a module temp folder; the real run folder is tracked on first use."""
    return rb.Inputs(tmp_path_factory.mktemp("inputs"))


@pytest.fixture(scope="module")
def scenes():
    return rb.Scenes(rb.SMALL, rb.BASE_FRAMES)


@pytest.fixture(scope="module")
def base(scenes):
    return scenes.sequence(scenes.plan("baseline"))


# ----------------------------------------------------------------------------- bad input


@pytest.mark.parametrize("case", rb.BAD_INPUT, ids=[c.name for c in rb.BAD_INPUT])
def test_bad_input_is_one_line_and_exit_2(case, inputs) -> None:
    result = case.check(inputs)
    assert result.passed, result.outcome


def test_judge_rejects_tracebacks_and_extra_lines() -> None:
    """The check itself fails on what it must catch."""
    assert not rb.judge_error(rb.CliCall(None, "", "", "ValueError: x"), "x")[0]
    assert not rb.judge_error(rb.CliCall(2, "", "note: a\nmgslam run: error: f: x\n"), "f")[0]
    assert not rb.judge_error(rb.CliCall(1, "", "mgslam run: error: f: x\n"), "f")[0]
    assert not rb.judge_error(rb.CliCall(2, "", "mgslam run: error: x\n"), "f.txt")[0]
    assert rb.judge_error(rb.CliCall(2, "", "mgslam run: error: f.txt: x\n"), "f.txt")[0]


def test_corrupt_video_prints_one_line_in_a_real_process(inputs) -> None:
    """FFmpeg and OpenCV log from C; only a separate process sees those lines on stderr."""
    argv, needle = rb._video(inputs)
    proc = subprocess.run(
        [sys.executable, "-m", "mgslam.cli.main", *argv], capture_output=True, text=True
    )
    lines = [line for line in proc.stderr.splitlines() if line.strip()]
    assert proc.returncode == 2 and len(lines) == 1 and needle in lines[0], proc.stderr


def test_corrupt_frame_is_skipped_with_a_warning(inputs) -> None:
    result = rb.check_corrupt_frame_skipped(inputs)
    assert result.passed, result.outcome


def test_unwritable_output_folder_is_refused_before_tracking(inputs) -> None:
    """Root ignores folder modes: writability is probed with a real file."""
    from mgslam.cli.run_cmd import prepare_out_dir
    from mgslam.errors import MgslamError

    with pytest.raises(MgslamError, match="not writable"):
        prepare_out_dir(inputs.unwritable(), overwrite=False)


# ----------------------------------------------------------------------------- tracking


@pytest.mark.slow
@pytest.mark.parametrize(
    "case",
    ["blank frame", "blank run (10 frames)", "dropped frame", "pure rotation", "sudden jump"],
)
def test_tracking_survives(case: str, scenes, tmp_path: Path) -> None:
    plan = scenes.plan(case)
    reader = scenes.sequence(plan if "jump" in case or "run" in case else plan[:26])
    result, crash = rb.track(reader, tmp_path / "run")
    verdict = rb.judge_tracking(case, reader, result, crash)
    assert verdict.passed, f"{verdict.outcome}; {verdict.figure}"
    if case == "blank frame":
        assert 20 in result.summary["lost_frames"]
        assert [20, 20] in result.summary["lost_segments"] or any(
            a <= 20 <= b for a, b in result.summary["lost_segments"]
        )
    # a short loss resumes the segment; so does a jump of 36 degrees, relocalized against the
    # map (one trajectory: 6.1 cm ATE over all 34 frames and 2.2 m when measured)
    assert len(result.summary["segments"]) == 1
    if case == "sudden jump":
        assert 18 in result.summary["relocated_frames"]
        assert ate(reader.gt, result.trajectory, "sim3", 0.01).rmse < 0.12


def test_judge_tracking_flags_nan_and_unmarked_blank_frames(base, tmp_path: Path) -> None:
    """A fake result with a NaN pose and an unmarked blank frame fails the tracking check."""
    from types import SimpleNamespace

    from mgslam.trajectory import Trajectory, write_tum

    frames = list(base.frames[:6])
    frames[3] = type(frames[3])(
        3, frames[3].timestamp, np.zeros_like(frames[3].image), frames[3].intrinsics
    )
    reader = rb.FrameList(frames, base.gt.subset(np.arange(6)))
    poses = np.repeat(np.eye(4)[None], 6, axis=0)
    poses[2, 0, 3] = np.nan
    traj = Trajectory(reader.gt.timestamps, poses)
    write_tum(tmp_path / "trajectory.tum", traj)
    summary = {"lost_frames": [], "lost_segments": [], "initialized": True}
    fake = SimpleNamespace(summary=summary, trajectory=traj, out_dir=tmp_path)
    verdict = rb.judge_tracking("fake", reader, fake, None)
    assert not verdict.passed
    assert "non-finite" in verdict.outcome and "not marked lost" in verdict.outcome


# ----------------------------------------------------------------------------- crash safety


@pytest.mark.slow
def test_ctrl_c_leaves_a_consistent_run_folder(base, tmp_path: Path) -> None:
    result = rb.check_interrupt(tmp_path, base, at=14)
    assert result.passed, result.outcome


@pytest.mark.slow
def test_error_mid_run_writes_outputs_then_fails(base, tmp_path: Path) -> None:
    result = rb.check_error_mid_run(tmp_path, base, at=14)
    assert result.passed, result.outcome


@pytest.mark.slow
def test_hard_kill_keeps_the_checkpointed_trajectory(base, tmp_path: Path) -> None:
    result = rb.check_hard_kill(tmp_path, base, at=13, every=5)
    assert result.passed, f"{result.outcome}; {result.figure}"


def test_failed_write_keeps_the_old_file(tmp_path: Path) -> None:
    result = rb.check_atomic_write(tmp_path)
    assert result.passed, result.outcome


def test_segments_and_finite_filter() -> None:
    from mgslam.slam import _finite_poses, _segments
    from mgslam.trajectory import Trajectory

    assert _segments([5, 3, 4, 9, 11, 10, 20]) == [[3, 5], [9, 11], [20, 20]]
    poses = np.repeat(np.eye(4)[None], 4, axis=0)
    poses[1, 2, 3] = np.inf
    kept, dropped = _finite_poses(Trajectory(np.arange(4.0), poses))
    assert len(kept) == 3 and np.all(np.isfinite(kept.poses)) and dropped == []


# ----------------------------------------------------------------------------- repeatability


@pytest.mark.slow
def test_same_seed_same_trajectory_bit_for_bit(scenes, tmp_path: Path) -> None:
    short = scenes.sequence(scenes.plan("baseline")[:16])
    result = rb.check_reproducible(tmp_path, short)
    assert result.passed, result.outcome


def test_update_growth_fit_tells_linear_from_quadratic() -> None:
    frames = np.arange(3000, dtype=np.float64)
    flat = rb.update_growth(20.0 + 0.0 * frames)
    linear = rb.update_growth(5.0 + 0.01 * frames)
    quadratic = rb.update_growth(5.0 + 1e-5 * frames**2)
    assert abs(flat["exponent"]) < 0.05 and not flat["superlinear"]
    assert 0.5 < linear["exponent"] <= 1.05 and not linear["superlinear"]
    assert quadratic["exponent"] > 1.1 and quadratic["superlinear"]
