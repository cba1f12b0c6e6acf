"""Pair headings: each frame pair's direction of travel from its flows and from the run's poses."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from mgslam.cli.main import main
from mgslam.data.synthetic import camera_path
from mgslam.errors import MgslamError
from mgslam.inspect.graph import GraphSnapshot
from mgslam.inspect.headings import heading_report, line_angle, pair_headings, pose_essential
from mgslam.trajectory import Trajectory, write_tum


def _ground_truth(run_dir: Path) -> Trajectory:
    """The conftest run's camera path (the first frames of the built-in loop at 15 Hz)."""
    snap = GraphSnapshot.load(run_dir)
    frames = int(max(snap.frames.max(), snap.dropped_frames.max(initial=0))) + 1
    return camera_path("loop", 400, 15.0, 0).subset(np.arange(frames))


def test_line_angle_ignores_the_sign() -> None:
    assert line_angle(np.array([1.0, 0, 0]), np.array([-2.0, 0, 0])) == pytest.approx(0.0)
    assert line_angle(np.array([1.0, 0, 0]), np.array([0, 0, 3.0])) == pytest.approx(90.0)
    assert line_angle(np.array([1.0, 1.0, 0]), np.array([1.0, 0, 0])) == pytest.approx(45.0)


def test_pose_essential_holds_a_seen_point() -> None:
    host, target = np.eye(4), np.eye(4)
    target[:3, 3] = [0.3, -0.1, 0.2]
    assert pose_essential(host, host)[0] is None
    point = np.array([0.4, -0.2, 3.0])  # world = host camera frame
    ray_host = point / point[2]
    in_target = point - target[:3, 3]
    ray_target = in_target / in_target[2]
    e, t = pose_essential(host, target)
    assert np.allclose(t, -target[:3, 3])
    assert e is not None and abs(ray_target @ e @ ray_host) < 1e-12


def test_headings_of_a_synthetic_run(synthetic_run_dir: Path) -> None:
    snap = GraphSnapshot.load(synthetic_run_dir)
    gt = _ground_truth(synthetic_run_dir)
    result = pair_headings(snap, gt)
    report = heading_report(result)
    assert report["all"]["pairs"] == len(result.gap) > 10
    assert sum(b["pairs"] for b in report["bins"]) == report["all"]["pairs"]
    # rendered frames: the run's poses travel the truth's way and its flows lie on the truth's
    # epipolar lines (measured: 2.7 and 4.8 degrees, 0.06 px)
    assert report["all"]["run_deg"] < 10.0 and report["all"]["flow_deg"] < 10.0
    assert report["all"]["gt_px"] < 0.3 and report["all"]["flow_px"] < 0.3
    # the path backwards: the truth's directions leave both (measured 13.9 and 13.3 degrees)
    # and the flows lie far from its epipolar lines (15 px)
    wrong = Trajectory(gt.timestamps, gt.poses[::-1].copy())
    off = heading_report(pair_headings(snap, wrong))["all"]
    assert off["run_deg"] > 8.0 and off["flow_deg"] > 8.0 and off["gt_px"] > 5.0
    with pytest.raises(MgslamError, match="no frame pair has 100000 weighted edges"):
        pair_headings(snap, gt, min_edges=100000)


def test_headings_command(synthetic_run_dir: Path, tmp_path: Path, capsys) -> None:
    gt_file = tmp_path / "gt.tum"
    write_tum(gt_file, _ground_truth(synthetic_run_dir))
    assert main(["graph", "headings", str(synthetic_run_dir), "--gt", str(gt_file)]) == 0
    lines = capsys.readouterr().out.strip().splitlines()
    assert lines[1].split()[:3] == ["frame", "gap", "pairs"] and lines[-1].startswith("all")
    run = str(synthetic_run_dir)
    assert main(["graph", "headings", run, "--gt", str(gt_file), "--json", "-"]) == 0
    report = json.loads(capsys.readouterr().out)
    assert report["all"]["pairs"] > 10 and report["bins"][0]["gaps"] == [1, 1]
    # too many edges asked of each pair: one line, exit status 2
    assert main(["graph", "headings", run, "--gt", str(gt_file), "--min-edges", "100000"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "lower --min-edges" in err[0]
