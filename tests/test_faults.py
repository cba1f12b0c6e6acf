"""Fault injection (tests/fault_cases.py): interrupts and kills at every stage of a run, two
writers, two renderers with a private cache, damaged frames. Each case checks that the run
folder ends whole, the exit status and that no traceback is printed."""

from __future__ import annotations

import signal
from pathlib import Path

import fault_cases as fc
import pytest


@pytest.fixture(scope="module")
def seq(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """138 frames (24 renders there and back, three times): several seconds of tracking."""
    return fc.write_sequence(tmp_path_factory.mktemp("faults") / "seq", frames=24, laps=3)


def _passes(result: fc.Result) -> None:
    assert result.passed, f"{result.case}: {result.outcome} ({result.figure})"


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM], ids=["SIGINT", "SIGTERM"])
def test_interrupt_while_tracking_writes_what_was_tracked(seq, tmp_path: Path, sig) -> None:
    _passes(fc.check_interrupt_tracking(tmp_path, seq, sig))


def test_second_interrupt_still_writes_the_trajectory(seq, tmp_path: Path) -> None:
    _passes(fc.check_double_interrupt(tmp_path, seq))


def test_interrupt_in_the_refinement_keeps_the_map_as_it_stands(seq, tmp_path: Path) -> None:
    _passes(fc.check_interrupt_refinement(tmp_path, seq))


def test_interrupt_while_writing_writes_the_outputs_whole(seq, tmp_path: Path) -> None:
    _passes(fc.check_signal_while_writing(tmp_path, seq))


def test_kill_while_writing_keeps_the_previous_run(seq, tmp_path: Path) -> None:
    _passes(fc.check_interrupt_while_writing(tmp_path, seq))


def test_kill_while_tracking_leaves_a_partial_run(seq, tmp_path: Path) -> None:
    _passes(fc.check_kill_tracking(tmp_path, seq, frames=20))


def test_kill_of_an_overwrite_keeps_the_previous_run(seq, tmp_path: Path) -> None:
    _passes(fc.check_kill_overwrite(tmp_path, seq))


@pytest.mark.parametrize("delay", [0.3, 1.0])
def test_interrupt_at_start_up_is_one_line(seq, tmp_path: Path, delay: float) -> None:
    _passes(fc.check_startup_interrupt(tmp_path, seq, delay))


def test_second_writer_is_refused_and_a_stale_lock_taken_over(seq, tmp_path: Path) -> None:
    _passes(fc.check_second_writer(tmp_path, seq))


def test_two_renderers_share_one_cache(tmp_path: Path) -> None:
    _passes(fc.check_concurrent_renders(tmp_path))


def test_damaged_frames_are_skipped_and_listed(tmp_path: Path) -> None:
    _passes(fc.check_damaged_frames(tmp_path))


def test_too_many_damaged_frames_end_the_run_with_one_line(tmp_path: Path) -> None:
    _passes(fc.check_too_many_damaged(tmp_path))


def test_threads_are_pinned_before_worker_threads(tmp_path: Path) -> None:
    _passes(fc.check_threads_before_workers(tmp_path))


def test_folder_state_tells_mixed_from_whole(tmp_path: Path) -> None:
    """The judge itself: a trajectory beside another run's summary is mixed."""
    out = tmp_path / "run"
    out.mkdir()
    assert fc.folder_state(out)[0] == "empty"
    (out / "summary.json").write_text('{"frames_with_pose": 3, "partial": true}\n')
    (out / "trajectory.tum").write_text("0 0 0 0 0 0 0 1\n1 0 0 0 0 0 0 1\n")
    assert fc.folder_state(out)[0] == "mixed"
    (out / "trajectory.tum").write_text("0 0 0 0 0 0 0 1\n1 0 0 0 0 0 0 1\n2 0 0 0 0 0 0 1\n")
    assert fc.folder_state(out)[0] == "partial"
    assert fc.no_traceback("mgslam run: error: x") and not fc.no_traceback("Traceback (most")


def test_run_folder_moves_in_whole_without_an_atomic_exchange(tmp_path: Path, monkeypatch) -> None:
    """Where the system cannot swap two folders, two renames still replace the old run."""
    from mgslam import runfolder

    target = tmp_path / "run"
    target.mkdir()
    (target / "summary.json").write_text('{"frames": 1}\n')
    monkeypatch.setattr(runfolder, "exchange", lambda a, b: False)
    with runfolder.RunFolder(target, overwrite=True) as folder:
        assert folder.staging is not None and folder.holds_complete_run()
        assert not folder.checkpoint(lambda f: (f / "summary.json").write_text("{}\n"))
        (folder.staging / "summary.json").write_text('{"frames": 2}\n')
        folder.publish()
    assert (target / "summary.json").read_text() == '{"frames": 2}\n'
    assert sorted(p.name for p in tmp_path.iterdir()) == ["run"]


def test_truncated_images_and_principal_points_are_refused() -> None:
    from mgslam.camera import Intrinsics, checked
    from mgslam.data.base import truncation
    from mgslam.errors import MgslamError

    jpeg = b"\xff\xd8\xff\xe0" + b"\x00" * 64
    assert "truncated JPEG" in truncation(jpeg)
    assert truncation(jpeg + b"\xff\xd9") is None and truncation(jpeg + b"\xff\xd9\x00\x00") is None
    png = b"\x89PNG\r\n\x1a\n" + b"\x00" * 64
    assert "truncated PNG" in truncation(png)
    assert truncation(png + b"IEND\xaeB`\x82") is None and truncation(b"BM....") is None
    assert checked(Intrinsics(50, 50, 31.5, 23.5, 64, 48))
    with pytest.raises(MgslamError, match="calib.txt: principal point .* outside the 64x48"):
        checked(Intrinsics(50, 50, 31.5, 48.0, 64, 48), "calib.txt")


def test_only_the_mgslam_program_defers_early_interrupts() -> None:
    from mgslam.interrupts import is_program

    assert is_program(["/venv/bin/python", "/venv/bin/mgslam", "run"])
    assert is_program(["python", "-m", "mgslam", "run"])
    assert is_program(["python", "-X", "importtime", "-m", "mgslam.cli.main", "run"])
    assert not is_program(["python", "-m", "pytest", "-q"])
    assert not is_program(["python", "tools/robustness.py"]) and not is_program(["python", "-c"])
