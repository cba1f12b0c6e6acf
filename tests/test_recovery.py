"""Runs that must not end early or split, and reruns that repeat: the regressions of the crashes
on real footage with loop closure (an iSAM2 IndeterminateSystemException, then a "key already
exists" from the next update), of loop closures applied at timing-dependent moments, and of
frames lost where they could have been relocated."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

import gtsam
import numpy as np
import pytest
from shared_data import SHARED_DATA

from mgslam.backend.isam2 import ISAM2Backend
from mgslam.backend.solvers import D, X
from mgslam.config import load_config
from mgslam.data.memory import FrameList
from mgslam.factors.batches import BatchKind
from mgslam.slam import run_slam
from mgslam.trajectory import read_tum

REAL = SHARED_DATA / "real"
RPY = REAL / "rgbd_dataset_freiburg1_rpy"


def _config(**sections: dict) -> dict:
    layer: dict = {"loop": {"enabled": False}, "mapping": {"enabled": False}}
    for key, value in sections.items():
        layer.setdefault(key, {}).update(value)
    return load_config("synthetic", overrides=[layer])


def test_new_segments_continue_at_the_old_scene_depth(
    room: Callable[..., FrameList], tmp_path: Path
) -> None:
    """Two jumps to unseen views start two new segments, each at the scene depth the one before
    ended at. The depths of a restart were scaled twice (a view of the triangulated points was
    scaled in place, then again), so a chain of restarts on fr1/rpy shrank the scene to 0.006 of
    its depth until iSAM2 found the system indeterminate."""
    reader = room([*range(18), *range(200, 216), *range(100, 116)])
    summary = run_slam(reader, _config(), tmp_path / "run", progress=False).summary
    depths = summary["segment_depths"]
    assert [d["frame"] for d in depths] == summary["segments"] and len(depths) == 3
    assert depths[0]["previous_depth"] is None
    for segment in depths[1:]:  # measured: equal to 1e-4 (a median of 96 inverses)
        assert segment["depth"] == pytest.approx(segment["previous_depth"], rel=1e-3)
    assert depths[-1]["depth"] < 2.0 * depths[0]["depth"]  # measured 1.06 (2.9 and 17 before)


def test_a_lost_frame_is_relocated_against_older_keyframes(
    room: Callable[..., FrameList], tmp_path: Path
) -> None:
    """The camera jumps back to where it was 12 frames before: the motion model's guess is far
    off, and the frame is located by aligning older keyframes' patches into it from scratch
    (without: frames 30-34 lost, 8.4 cm)."""
    reader = room([*range(30), *range(18, 34)])
    summary = run_slam(reader, _config(), tmp_path / "run", progress=False).summary
    assert summary["relocated_frames"] == [30] and summary["lost_frames"] == []
    assert summary["segments"] == [0]
    assert summary["ate"]["ate.rmse"] < 0.04  # measured 0.018 m


def test_a_20_frame_blackout_returns_to_the_same_trajectory(
    room: Callable[..., FrameList], tmp_path: Path
) -> None:
    """Blank frames while the camera moves on: the frames after them continue the segment, in
    its frame and scale (one Sim(3) aligns before and after together)."""
    from mgslam.eval.metrics import ate

    reader = room(list(range(70)))
    for frame in reader.frames[26:46]:
        frame.image = np.zeros_like(frame.image)
    result = run_slam(reader, _config(), tmp_path / "run", progress=False)
    assert result.summary["segments"] == [0] and result.summary["lost_segments"] == [[26, 45]]
    gt, est = reader.gt, result.trajectory
    before, after = np.arange(26), np.arange(46, 70)
    error = {
        name: ate(gt.subset(part), est.subset(part), "sim3", 0.01).rmse
        for name, part in (("before", before), ("after", after), ("both", np.r_[before, after]))
    }
    assert error["after"] < 2.0 * error["before"]  # measured 1.6 and 1.9 cm
    assert error["both"] < 0.06  # measured 3.0 cm: the same trajectory


@pytest.mark.slow
def test_a_loop_joins_a_new_segment_to_the_old_map(
    room: Callable[..., FrameList], tmp_path: Path
) -> None:
    """A jump to an unseen part of the room starts a new segment; when the camera comes back to
    the start, the loop between the segments removes the new one's gauge, and one Sim(3) aligns
    the whole trajectory (measured 0.41 m over the 260 frames; 1.40 m unjoined)."""
    reader = room([*range(40), *range(200, 400), *range(20)])
    config = _config(loop={"enabled": True, "descriptor": "gradient", "r_recent": 5})
    summary = run_slam(reader, config, tmp_path / "run", progress=False).summary
    assert len(summary["segments"]) == 2
    assert summary["joins"] == [[summary["segments"][1], 0]]
    assert summary["ate"]["ate.rmse"] < 0.8


def _indeterminate_backend(messages: list[str]) -> tuple[ISAM2Backend, np.ndarray]:
    """A backend whose next update has a depth vector no factor constrains."""
    backend = ISAM2Backend(warn=messages.append)
    backend.add_pose(0, np.eye(4))
    prior = gtsam.PriorFactorPose3(X(0), gtsam.Pose3(), gtsam.noiseModel.Isotropic.Sigma(6, 1e-3))
    backend.set_batch("gauge", BatchKind.PRIOR, [prior])
    backend.update()
    pose = np.eye(4)
    pose[:3, 3] = [0.3, 0.0, 0.1]
    backend.add_pose(1, pose)
    backend.add_depths(1, np.arange(3), np.full(3, 0.5))
    point = gtsam.Values()
    point.insert(X(1), gtsam.Pose3(pose))
    point.insert(D(1), np.full(3, 0.5))
    # constrains the pose fully, the depth vector not at all
    linear = gtsam.JacobianFactor(
        X(1), np.eye(6), D(1), np.zeros((6, 3)), np.zeros(6), gtsam.noiseModel.Unit.Create(6)
    )
    backend.set_batch("e0-1", BatchKind.WINDOW, [gtsam.LinearContainerFactor(linear, point)])
    return backend, pose


def test_indeterminate_update_is_recovered_and_the_graph_goes_on() -> None:
    messages: list[str] = []
    backend, pose = _indeterminate_backend(messages)
    backend.update()  # raised IndeterminateSystemException (near d1) and ended the run
    assert len(backend.recoveries) == 1
    event = backend.recoveries[0]
    assert "Indeterminate" in event["error"] and "d1" in event["anchored"]
    assert len(messages) == 1 and "\n" not in messages[0]
    assert messages[0].startswith("warning: iSAM2 update failed")
    np.testing.assert_allclose(backend.pose(1), pose, atol=1e-9)
    np.testing.assert_allclose(backend.host_depths(1), 0.5, atol=1e-9)
    # the next update adds new variables once: the failed update's were not inserted twice
    backend.add_pose(2, pose)
    backend.set_batch(
        "a2",
        BatchKind.PRIOR,
        [gtsam.PriorFactorPose3(X(2), gtsam.Pose3(pose), gtsam.noiseModel.Isotropic.Sigma(6, 1))],
    )
    backend.update()
    assert len(backend.recoveries) == 1
    np.testing.assert_allclose(backend.pose(2), pose, atol=1e-9)


class _FailingOnce:
    """An ISAM2 whose ``fail_at``-th update is applied and then reported failed, as gtsam leaves
    an ISAM2 whose elimination threw: variables and factors added, the Bayes tree half-changed."""

    calls = 0

    def __init__(self, isam: gtsam.ISAM2, fail_at: int):
        self._isam, self._fail_at = isam, fail_at

    def __getattr__(self, name: str):
        return getattr(self._isam, name)

    def update(self, *args):
        result = self._isam.update(*args)
        _FailingOnce.calls += 1
        if _FailingOnce.calls == self._fail_at:
            raise RuntimeError(
                "\nIndeterminate linear system detected while working near variable\n"
                "7205759403792793809 (Symbol: d5).\n\nThrown when a linear system is ill-posed."
            )
        return result


def test_a_solver_failure_mid_run_does_not_end_it(
    room: Callable[..., FrameList], tmp_path: Path, monkeypatch, capsys
) -> None:
    """The run goes on after the failure, counts it in the summary and warns in one line."""
    made = ISAM2Backend._new_isam
    _FailingOnce.calls = 0
    monkeypatch.setattr(
        ISAM2Backend, "_new_isam", lambda self: _FailingOnce(made(self), fail_at=25)
    )
    reader = room(list(range(40)))
    result = run_slam(reader, _config(), tmp_path / "run", progress=False)
    summary = result.summary
    assert summary["frames"] == 40 and not summary["interrupted"] and "error" not in summary
    assert len(summary["solver_recoveries"]) == 1
    assert summary["solver_recoveries"][0]["anchored"] == []  # the rebuild alone solved it
    warnings = [line for line in capsys.readouterr().err.splitlines() if "iSAM2" in line]
    assert len(warnings) == 1 and "(Symbol: d5)" in warnings[0]
    assert len(read_tum(tmp_path / "run" / "trajectory.tum")) == 40
    assert summary["ate"]["ate.rmse"] < 0.05  # measured 0.006 m, as without the failure


@pytest.mark.slow
def test_pinned_reruns_with_loop_closure_are_identical_on_real_footage(tmp_path: Path) -> None:
    """Loops are applied a fixed number of keyframes after the keyframe that found them, so the
    worker thread's timing cannot change a run."""
    if not RPY.is_dir():
        pytest.skip(f"{RPY} is absent (the real development data of MGSLAM_DATA)")
    from mgslam.data.detect import open_sequence

    config = load_config(
        "tum",
        overrides=[
            {
                "data": {"max_frames": 150},
                "loop": {"enabled": True, "descriptor": "gradient", "r_recent": 10},
                "mapping": {"enabled": False},
                "run": {"seed": 2, "threads": 1},
            }
        ],
    )
    texts, loops = [], []
    for k in range(2):
        reader = open_sequence(RPY, width=640, height=480)
        result = run_slam(reader, config, tmp_path / f"run{k}", progress=False)
        texts.append((tmp_path / f"run{k}" / "trajectory.tum").read_bytes())
        loops.append(len(result.summary["loops"]))
    assert loops[0] > 0, "the clip closed no loop: the check would not cover loop closure"
    assert loops[0] == loops[1]
    assert texts[0] == texts[1]
    # and the run it repeats tracks: every frame posed, few lost, a real ATE bound
    summary = result.summary
    assert summary["frames"] == summary["frames_with_pose"] == 150
    assert len(summary["lost_frames"]) <= 10  # measured 2 (113-114)
    assert summary["ate"]["matched"] == 150 and summary["ate"]["ate.rmse"] < 0.06  # 0.025 m
