"""Flow errors against ground-truth epipolar geometry: the Sampson distance and the graph tool."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest

from mgslam.cli.main import main
from mgslam.data.synthetic import camera_path
from mgslam.errors import MgslamError
from mgslam.eval.epipolar import fundamental_matrices, sampson_distances
from mgslam.inspect.flow_errors import EdgeFlowErrors, edge_flow_errors, flow_error_report
from mgslam.inspect.graph import GraphSnapshot
from mgslam.trajectory import Trajectory, write_tum

K = np.array([[400.0, 0.0, 320.0], [0.0, 410.0, 240.0], [0.0, 0.0, 1.0]])


def _pose(axis: list[float], angle: float, centre: list[float]) -> np.ndarray:
    m = np.eye(4)
    m[:3, :3] = cv2.Rodrigues(np.asarray(axis, float) * angle)[0]
    m[:3, 3] = centre
    return m


def _views(rng: np.random.Generator, n: int = 50) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Two cameras and exact projections of random points in front of both."""
    host = _pose([0.1, 1.0, 0.2], 0.05, [0.0, 0.0, 0.0])
    target = _pose([0.3, -1.0, 0.1], 0.12, [0.3, 0.05, 0.1])
    cam = np.c_[rng.uniform(-1, 1, (n, 2)), rng.uniform(2, 6, n)]  # host camera frame
    world = cam @ host[:3, :3].T + host[:3, 3]
    pix = []
    for m in (host, target):
        c = (world - m[:3, 3]) @ m[:3, :3]
        q = c @ K.T
        pix.append(q[:, :2] / q[:, 2:])
    return np.stack([host] * n), np.stack([target] * n), np.stack(pix)


def test_exact_matches_lie_on_their_epipolar_lines() -> None:
    hosts, targets, (p1, p2) = _views(np.random.default_rng(0))
    assert np.max(sampson_distances(K, hosts, targets, p1, p2)) < 1e-9


def test_sampson_distance_measures_the_offset_from_the_epipolar_line() -> None:
    hosts, targets, (p1, p2) = _views(np.random.default_rng(1))
    f, _ = fundamental_matrices(K, hosts, targets)
    line = np.einsum("nij,nj->ni", f, np.c_[p1, np.ones(len(p1))])[:, :2]
    normal = line / np.linalg.norm(line, axis=1, keepdims=True)
    along = np.c_[-normal[:, 1], normal[:, 0]]
    # 2 px across the line: moving the target back is one correction, so at most 2 px; the host
    # point takes part of it, so more than 1 px here (its line moves about as fast)
    across = sampson_distances(K, hosts, targets, p1, p2 + 2.0 * normal)
    assert np.all((across > 1.0) & (across <= 2.0 + 1e-9))
    # along the line a match stays consistent with the geometry (the depth explains it)
    assert np.max(sampson_distances(K, hosts, targets, p1, p2 + 5.0 * along)) < 1e-6
    # no baseline, no epipolar geometry
    still = sampson_distances(K, hosts, hosts, p1, p2)
    assert np.all(np.isnan(still))


def _ground_truth(run_dir: Path) -> Trajectory:
    """The conftest run's camera path (the first frames of the built-in loop at 15 Hz)."""
    snap = GraphSnapshot.load(run_dir)
    path = camera_path("loop", 400, 15.0, 0)
    frames = int(max(snap.frames.max(), snap.dropped_frames.max(initial=0))) + 1
    return path.subset(np.arange(frames))


def test_flow_errors_of_a_synthetic_run(synthetic_run_dir: Path) -> None:
    snap = GraphSnapshot.load(synthetic_run_dir)
    gt = _ground_truth(synthetic_run_dir)
    result = edge_flow_errors(snap, gt)
    assert len(result.errors) > 0.9 * snap.num_edges
    report = flow_error_report(result)
    # rendered frames: the flow is accurate to a fraction of a pixel (measured: 0.045 px median,
    # and 11.6 px against the reversed path below)
    assert report["matched"]["median_px"] < 0.3
    assert sum(b["edges"] for b in report["bins"]) == report["matched"]["edges"]
    # a ground truth that never moves has no epipolar geometry: one error that says so
    still = Trajectory(gt.timestamps, np.stack([np.eye(4)] * len(gt)))
    with pytest.raises(MgslamError, match="no epipolar geometry"):
        edge_flow_errors(snap, still)
    # a camera path that is not the run's gives large errors
    wrong = Trajectory(gt.timestamps, gt.poses[::-1].copy())
    assert flow_error_report(edge_flow_errors(snap, wrong))["matched"]["median_px"] > 5.0


def test_flow_errors_command(synthetic_run_dir: Path, tmp_path: Path, capsys) -> None:
    gt_file = tmp_path / "gt.tum"
    write_tum(gt_file, _ground_truth(synthetic_run_dir))
    assert main(["graph", "flow-errors", str(synthetic_run_dir), "--gt", str(gt_file)]) == 0
    out = capsys.readouterr().out
    assert "from their epipolar lines" in out and "rank correlation" in out
    assert (
        main(["graph", "flow-errors", str(synthetic_run_dir), "--gt", str(gt_file), "--json", "-"])
        == 0
    )
    report = json.loads(capsys.readouterr().out)
    assert report["edges"] == GraphSnapshot.load(synthetic_run_dir).num_edges
    # ground truth of other times matches no frame: one line, exit status 2
    write_tum(gt_file, Trajectory(100.0 + np.arange(3) / 15.0, np.stack([np.eye(4)] * 3)))
    assert main(["graph", "flow-errors", str(synthetic_run_dir), "--gt", str(gt_file)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "no edge has ground-truth poses" in err[0]


def test_flow_errors_without_ground_truth_says_what_to_pass(
    synthetic_run_dir: Path, capsys
) -> None:
    assert main(["graph", "flow-errors", str(synthetic_run_dir)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "--gt FILE" in err[0]


def test_report_without_weight_spread_has_no_rank_correlation() -> None:
    report = flow_error_report(EdgeFlowErrors(np.ones(3), np.array([0.1, 0.5, 2.0]), 3))
    assert report["spearman"] is None and report["matched"]["edges"] == 3
