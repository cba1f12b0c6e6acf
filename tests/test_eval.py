"""Trajectory evaluation: association, Umeyama alignment, ATE/RPE, plot, agreement with evo."""

from __future__ import annotations

import copy
import json
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from scipy.spatial.transform import Rotation
from shared_data import SHARED_DATA

from mgslam.errors import MgslamError
from mgslam.eval.align import align, umeyama
from mgslam.eval.associate import associate, interpolated_poses, nearest_stamps
from mgslam.eval.metrics import (
    ate,
    evaluate,
    evaluate_files,
    format_figures,
    rpe,
    still_camera_rmse,
)
from mgslam.eval.motion import camera_frame_steps, error_by_timescale, translation_agreement
from mgslam.eval.offset import fit_reference_offset
from mgslam.eval.plot import plot_trajectories, top_view_axes
from mgslam.geometry import make_pose, rot_to_quat
from mgslam.trajectory import Trajectory, read_trajectory

DATA = SHARED_DATA
needs_data = pytest.mark.skipif(
    not DATA.is_dir(), reason=f"reference data folder {DATA} is absent (set MGSLAM_DATA)"
)


def random_trajectory(rng: np.random.Generator, n: int, dt: float = 0.05) -> Trajectory:
    """A smooth-ish random camera trajectory with jittered timestamps."""
    stamps = 100.0 + np.cumsum(rng.uniform(0.8 * dt, 1.2 * dt, n))
    positions = np.cumsum(rng.normal(0.0, 0.05, (n, 3)), axis=0)
    rotvecs = np.cumsum(rng.normal(0.0, 0.05, (n, 3)), axis=0)
    poses = np.tile(np.eye(4), (n, 1, 1))
    poses[:, :3, :3] = Rotation.from_rotvec(rotvecs).as_matrix()
    poses[:, :3, 3] = positions
    return Trajectory(stamps, poses)


def similarity(rng: np.random.Generator, scale: float) -> tuple[np.ndarray, float]:
    return make_pose(Rotation.random(random_state=rng).as_matrix(), rng.normal(0, 2, 3)), scale


def perturbed(rng: np.random.Generator, traj: Trajectory, sigma: float) -> Trajectory:
    poses = traj.poses.copy()
    poses[:, :3, 3] += rng.normal(0.0, sigma, (len(traj), 3))
    noise = Rotation.from_rotvec(rng.normal(0.0, sigma, (len(traj), 3))).as_matrix()
    poses[:, :3, :3] = poses[:, :3, :3] @ noise
    return Trajectory(traj.timestamps.copy(), poses)


# --- association -------------------------------------------------------------------------


def test_nearest_stamps_picks_nearest_within_max_diff_ties_to_earlier() -> None:
    targets = np.array([0.0, 1.0, 2.0, 3.0])
    stamps = np.array([-0.02, 0.004, 0.5, 1.994, 3.009, 3.02])
    i, j = nearest_stamps(stamps, targets, 0.01)
    assert i.tolist() == [1, 3, 4] and j.tolist() == [0, 2, 3]
    # 0.5 is as far from 0 as from 1: the earlier wins (when within max_diff).
    i, j = nearest_stamps(np.array([0.5]), targets, 0.6)
    assert j.tolist() == [0]
    # Unsorted targets are searched linearly, with the same answer.
    order = np.array([2, 0, 3, 1])
    i2, j2 = nearest_stamps(stamps, targets[order], 0.01)
    assert i2.tolist() == [1, 3, 4] and order[j2].tolist() == [0, 2, 3]


def test_associate_iterates_over_the_shorter_trajectory_and_applies_offset() -> None:
    poses = np.tile(np.eye(4), (5, 1, 1))
    gt = Trajectory(np.arange(5) * 0.1, poses)
    est = Trajectory(np.array([0.103, 0.305]), poses[:2])
    gt_idx, est_idx = associate(gt, est, max_diff=0.01)
    assert gt_idx.tolist() == [1, 3] and est_idx.tolist() == [0, 1]
    # The estimate's clock runs 0.1 s behind: offset is added to its stamps.
    gt_idx, est_idx = associate(gt, est, max_diff=0.01, offset=0.1)
    assert gt_idx.tolist() == [2, 4] and est_idx.tolist() == [0, 1]
    # A longer estimate: every ground-truth pose looks for its nearest estimated pose.
    dense = Trajectory(np.arange(50) * 0.01 + 0.001, np.tile(np.eye(4), (50, 1, 1)))
    gt_idx, est_idx = associate(gt, dense, max_diff=0.005)
    assert gt_idx.tolist() == [0, 1, 2, 3, 4] and est_idx.tolist() == [0, 10, 20, 30, 40]


def test_associate_without_matches_names_both_files() -> None:
    poses = np.tile(np.eye(4), (3, 1, 1))
    gt = Trajectory([0.0, 1.0, 2.0], poses)
    est = Trajectory([0.5, 1.5, 2.5], poses)
    with pytest.raises(MgslamError, match=r"no timestamps matched between gt\.txt and est\.txt"):
        associate(gt, est, 0.01, gt_name="gt.txt", est_name="est.txt")
    with pytest.raises(MgslamError, match="within max_diff 0.01"):
        associate(gt, est)
    with pytest.raises(MgslamError, match="max_diff"):
        associate(gt, est, max_diff=-1.0)


def test_interpolated_poses_follow_a_steady_turn_between_samples() -> None:
    # 100 Hz samples of a camera turning at 40 degrees/s about a tilted axis while moving along x
    axis = np.array([0.2, 1.0, 0.1]) / np.linalg.norm([0.2, 1.0, 0.1])
    rate = np.radians(40.0)

    def pose(t: float) -> np.ndarray:
        return make_pose(Rotation.from_rotvec(axis * rate * t).as_matrix(), [0.3 * t, 0, 0])

    times = np.arange(0, 1, 0.01)
    gt = Trajectory(times, np.stack([pose(t) for t in times]))
    stamps = np.array([0.1234, 0.5555, 0.9905, 2.0])
    kept, poses = interpolated_poses(gt, stamps, max_diff=0.02)
    assert kept.tolist() == [0, 1, 2]  # 2.0 s has no sample near it
    for i, p in zip(kept, poses, strict=True):
        truth = pose(stamps[i])
        turn = Rotation.from_matrix(truth[:3, :3].T @ p[:3, :3]).magnitude()
        if stamps[i] < times[-1]:  # between two samples: exact for a steady turn
            assert turn < 1e-9 and np.allclose(p[:3, 3], truth[:3, 3])
        else:  # after the last sample: its nearest pose, 0.5 ms of the turn away
            assert abs(np.degrees(turn) - 40.0 * (stamps[i] - times[-1])) < 1e-9
    # the nearest sample of 0.1234 s is 3.4 ms away: 0.136 degrees of the turn
    _, nearest = nearest_stamps(stamps[:1], times, 0.02)
    off = Rotation.from_matrix(pose(stamps[0])[:3, :3].T @ gt.poses[nearest[0], :3, :3])
    assert abs(np.degrees(off.magnitude()) - 0.136) < 1e-3


# --- alignment ---------------------------------------------------------------------------


def test_umeyama_recovers_a_similarity() -> None:
    rng = np.random.default_rng(1)
    src = rng.normal(0, 1, (40, 3))
    (t, s) = similarity(rng, 2.5)
    dst = s * src @ t[:3, :3].T + t[:3, 3]
    r_est, t_est, s_est = umeyama(src, dst, with_scale=True)
    assert np.allclose(r_est, t[:3, :3], atol=1e-10)
    assert np.allclose(t_est, t[:3, 3], atol=1e-10)
    assert s_est == pytest.approx(2.5, abs=1e-10)
    r_rigid, _, s_rigid = umeyama(src, dst, with_scale=False)
    assert s_rigid == 1.0 and np.allclose(r_rigid, t[:3, :3], atol=1e-10)


def test_umeyama_returns_a_rotation_for_mirrored_points() -> None:
    rng = np.random.default_rng(2)
    src = rng.normal(0, 1, (20, 3))
    dst = src * np.array([1.0, 1.0, -1.0])  # a reflection: the best proper rotation is wanted
    r, _, _ = umeyama(src, dst, with_scale=True)
    assert np.linalg.det(r) == pytest.approx(1.0)
    assert np.allclose(r.T @ r, np.eye(3), atol=1e-12)


@pytest.mark.parametrize(
    ("src", "message"),
    [
        (np.array([[0.0, 0, 0], [1, 0, 0]]), "at least 3"),
        (np.ones((10, 3)), "identical"),
        (np.outer(np.arange(10.0), [1.0, 2.0, 3.0]), "line"),
    ],
)
def test_umeyama_degenerate_input(src: np.ndarray, message: str) -> None:
    dst = src + np.array([0.0, 0.0, 1.0])
    with pytest.raises(MgslamError, match=message):
        umeyama(src, dst, with_scale=True)


def test_align_modes() -> None:
    rng = np.random.default_rng(3)
    gt = random_trajectory(rng, 60)
    t, s = similarity(rng, 0.3)
    est = gt.transformed(t, s)  # the estimate: gt in another frame at another scale
    aligned, transform, scale = align(est, gt, "sim3")
    assert scale == pytest.approx(1 / 0.3)
    assert np.allclose(aligned.poses, gt.poses, atol=1e-9)
    assert np.allclose(transform[:3, :3].T @ transform[:3, :3], np.eye(3), atol=1e-12)
    _, _, se3_scale = align(est, gt, "se3")
    assert se3_scale == 1.0
    same, identity, one = align(est, gt, "none")
    assert np.array_equal(same.poses, est.poses) and np.array_equal(identity, np.eye(4))
    assert one == 1.0
    with pytest.raises(MgslamError, match="unknown alignment"):
        align(est, gt, "sim2")


# --- ATE / RPE ---------------------------------------------------------------------------


def test_ate_is_zero_for_a_similar_copy_and_scale_matters_for_se3() -> None:
    rng = np.random.default_rng(4)
    gt = random_trajectory(rng, 80)
    t, s = similarity(rng, 0.5)
    est = gt.transformed(t, s)
    result = ate(gt, est)
    assert result.rmse < 1e-9 and result.matched == 80 and result.align == "sim3"
    assert result.scale == pytest.approx(2.0)
    assert ate(gt, est, align="se3").rmse > 0.01
    assert ate(gt, est, align="none").rmse > 0.01


def test_an_estimate_of_noise_alone_scores_near_the_still_camera_and_a_good_one_below() -> None:
    rng = np.random.default_rng(5)
    gt = random_trajectory(rng, 200)
    still = still_camera_rmse(gt)
    positions = gt.positions
    assert still == pytest.approx(np.sqrt(np.mean(np.sum((positions - positions.mean(0)) ** 2, 1))))
    # motion unrelated to the truth: the Sim(3) alignment shrinks it, the error nears the still
    # camera's from below
    noise = random_trajectory(np.random.default_rng(6), 200)
    noise = Trajectory(gt.timestamps, noise.poses)
    assert 0.8 * still < ate(gt, noise).rmse <= still
    assert ate(gt, perturbed(rng, gt, 0.01)).rmse < 0.2 * still
    figures = evaluate(gt, noise)
    assert figures["ate.still_rmse"] == pytest.approx(still)
    assert "still camera" in format_figures(figures)


def test_ate_statistics_on_known_errors() -> None:
    poses = np.tile(np.eye(4), (4, 1, 1))
    poses[:, 0, 3] = [0.0, 1.0, 2.0, 3.0]
    gt = Trajectory(np.arange(4.0), poses)
    moved = poses.copy()
    moved[:, 1, 3] = [0.0, 0.1, 0.0, 0.3]
    result = ate(gt, Trajectory(np.arange(4.0), moved), align="none")
    errors = np.array([0.0, 0.1, 0.0, 0.3])
    assert np.allclose(result.errors, errors)
    assert result.rmse == pytest.approx(np.sqrt(np.mean(errors**2)))
    assert result.mean == pytest.approx(0.1) and result.median == pytest.approx(0.05)
    assert result.max == pytest.approx(0.3) and result.min == 0.0
    assert result.std == pytest.approx(np.std(errors))
    assert result.sse == pytest.approx(0.1)


def test_ate_with_too_few_matches_names_the_estimate() -> None:
    rng = np.random.default_rng(5)
    gt = random_trajectory(rng, 20)
    est = gt.subset(np.array([0, 1]))
    with pytest.raises(MgslamError, match=r"est\.txt: .*at least 3"):
        ate(gt, est, est_name="est.txt")


def test_rpe_pairs_and_known_errors() -> None:
    rng = np.random.default_rng(6)
    gt = random_trajectory(rng, 10)
    t, s = similarity(rng, 3.0)
    exact = rpe(gt, gt.transformed(t, s), delta=3)
    assert exact.pairs == 3 and exact.delta == 3  # pairs (0,3), (3,6), (6,9)
    assert exact.trans.max < 1e-9 and exact.rot_deg.max < 1e-6
    # One frame turned by 2 degrees about its own z axis and moved 5 cm along its own x axis.
    poses = gt.poses.copy()
    poses[4] = poses[4] @ make_pose(
        Rotation.from_euler("z", 2.0, degrees=True).as_matrix(), [0.05, 0.0, 0.0]
    )
    bumped = rpe(gt, Trajectory(gt.timestamps, poses), delta=1, align="none")
    assert bumped.pairs == 9
    assert np.count_nonzero(bumped.rot_errors_deg > 1e-6) == 2
    assert bumped.rot_deg.max == pytest.approx(2.0, abs=1e-9)
    assert bumped.trans_errors[3] == pytest.approx(0.05, abs=1e-12)
    with pytest.raises(MgslamError, match="at least 11 matched poses"):
        rpe(gt, gt, delta=10)
    with pytest.raises(MgslamError, match="delta"):
        rpe(gt, gt, delta=0)


def test_rpe_rotation_angle_is_accurate_for_tiny_angles() -> None:
    gt = Trajectory([0.0, 1.0], np.tile(np.eye(4), (2, 1, 1)))
    poses = gt.poses.copy()
    poses[1, :3, :3] = Rotation.from_rotvec([1e-7, 0.0, 0.0]).as_matrix()
    result = rpe(gt, Trajectory(gt.timestamps, poses), align="none")
    assert result.rot_deg.max == pytest.approx(np.degrees(1e-7), rel=1e-6)


def test_evaluate_figures_and_table() -> None:
    rng = np.random.default_rng(7)
    gt = random_trajectory(rng, 50)
    est = perturbed(rng, gt, 0.01)
    figures = evaluate(gt, est, align="se3", max_diff=0.01)
    for key in (
        "ate.rmse",
        "ate.mean",
        "ate.median",
        "ate.max",
        "ate.std",
        "rpe.trans.rmse",
        "rpe.rot.rmse_deg",
        "matched",
        "scale",
        "align",
    ):
        assert key in figures
    assert figures["align"] == "se3" and figures["matched"] == 50 and figures["scale"] == 1.0
    assert figures["ate.rmse"] == pytest.approx(ate(gt, est, align="se3").rmse)
    assert figures["rpe.rot.rmse_deg"] == pytest.approx(rpe(gt, est, align="se3").rot_deg.rmse)
    json.dumps(figures)  # plain values only
    table = format_figures(figures)
    assert "ATE rmse" in table and f"{figures['ate.rmse']:.6f}" in table


# --- plot --------------------------------------------------------------------------------


def test_top_view_axes() -> None:
    positions = np.zeros((3, 3))
    positions[:, 0] = [0.0, 5.0, 1.0]
    positions[:, 2] = [0.0, 0.1, 2.0]
    assert top_view_axes(positions) == (0, 2)


def test_plot_writes_a_png_atomically(tmp_path: Path) -> None:
    rng = np.random.default_rng(8)
    gt = random_trajectory(rng, 30)
    out = tmp_path / "plots" / "traj.png"
    plot_trajectories(gt, perturbed(rng, gt, 0.01), out, "a title")
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert sorted(p.name for p in out.parent.iterdir()) == ["traj.png"]
    blocker = tmp_path / "file"
    blocker.write_text("x")
    with pytest.raises(MgslamError, match="cannot write"):
        plot_trajectories(gt, gt, blocker / "traj.png", "t")


def test_evaluate_files_writes_json_and_plot(tmp_path: Path) -> None:
    from mgslam.trajectory import write_tum

    rng = np.random.default_rng(9)
    gt = random_trajectory(rng, 40)
    t, s = similarity(rng, 0.7)
    write_tum(tmp_path / "gt.txt", gt)
    write_tum(tmp_path / "est.txt", perturbed(rng, gt, 0.005).transformed(t, s))
    figures = evaluate_files(
        tmp_path / "gt.txt",
        tmp_path / "est.txt",
        delta=2,
        json_path=tmp_path / "out" / "f.json",
        plot_path=tmp_path / "out" / "f.png",
    )
    assert json.loads((tmp_path / "out" / "f.json").read_text()) == figures
    assert (tmp_path / "out" / "f.png").stat().st_size > 1000
    assert figures["scale"] == pytest.approx(1 / 0.7, rel=0.05)
    assert figures["rpe.delta"] == 2 and figures["rpe.pairs"] == 19


# --- reference data: agreement with evo ---------------------------------------------------


@needs_data
def test_ate_agrees_with_evo_on_fr2_desk() -> None:
    gt = read_trajectory(DATA / "trajectories" / "tum" / "fr2_desk_groundtruth.txt")
    est = read_trajectory(DATA / "reference_estimates" / "fr2_desk_ORB.txt")
    result = ate(gt, est, align="sim3", max_diff=0.01)
    # `evo_ape tum GT EST -as` (evo 1.38): RMSE 0.006123 m (../shared/data/README.md).
    assert result.rmse == pytest.approx(0.006123, abs=1e-5)
    assert result.matched == 2174


# Figures of evo 1.38.1's own functions (associate_trajectories, align with scale, APE/RPE
# translation_part and rotation_angle_deg) on the reference files, computed once by hand.
EVO_REFERENCE = [
    ("tum/fr2_desk_groundtruth.txt", "fr2_desk_ORB_kf_mono.txt", 118, 0.007729, 2.2280, 0.387090),
    (
        "tum/freiburg1_xyz-groundtruth.txt",
        "freiburg1_xyz-ORB_kf_mono.txt",
        32,
        0.009755,
        1.1056,
        0.884850,
    ),
    (
        "tum/freiburg1_xyz-groundtruth.txt",
        "freiburg1_xyz-rgbdslam.txt",
        785,
        0.013389,
        1.0080,
        0.353610,
    ),
    ("euroc/V102_groundtruth_euroc_format.csv", "V102.txt", 798, 0.083841, 0.9797, 0.357620),
]


@needs_data
@pytest.mark.parametrize(("gt_file", "est_file", "matched", "rmse", "scale", "rot"), EVO_REFERENCE)
def test_reference_estimates_match_evo(
    gt_file: str, est_file: str, matched: int, rmse: float, scale: float, rot: float
) -> None:
    gt = read_trajectory(DATA / "trajectories" / gt_file)
    est = read_trajectory(DATA / "reference_estimates" / est_file)
    figures = evaluate(gt, est)
    assert figures["matched"] == matched
    assert figures["ate.rmse"] == pytest.approx(rmse, abs=1e-5)
    assert figures["scale"] == pytest.approx(scale, abs=1e-3)
    assert figures["rpe.rot.rmse_deg"] == pytest.approx(rot, abs=1e-4)
    # Sanity: Sim(3) alignment never does worse than SE(3), and SE(3) never worse than none.
    assert figures["ate.rmse"] <= ate(gt, est, "se3").rmse + 1e-12
    assert ate(gt, est, "se3").rmse <= ate(gt, est, "none").rmse + 1e-12


# --- evo itself, when installed (the optional "evo" extra) --------------------------------


def _to_evo(traj: Trajectory) -> Any:
    """The trajectory as evo's PoseTrajectory3D (evo's type exists only when installed)."""
    from evo.core.trajectory import PoseTrajectory3D

    quat_wxyz = np.roll(rot_to_quat(traj.poses[:, :3, :3]), 1, axis=1)
    return PoseTrajectory3D(traj.positions.copy(), quat_wxyz, traj.timestamps.copy())


@pytest.mark.parametrize("seed", range(4))
def test_agrees_with_evo_on_random_trajectories(seed: int) -> None:
    pytest.importorskip("evo", reason="evo is not installed (pip install -e .[evo])")
    from evo.core import metrics, sync

    rng = np.random.default_rng(100 + seed)
    dense = random_trajectory(rng, 300, dt=0.01)
    t, s = similarity(rng, rng.uniform(0.2, 5.0))
    keep = np.sort(rng.choice(300, 120, replace=False))
    sparse = perturbed(rng, dense.subset(keep), 0.02)
    sparse = Trajectory(sparse.timestamps + rng.normal(0.0, 0.004, len(keep)), sparse.poses)
    sparse = sparse.subset(np.argsort(sparse.timestamps, kind="stable"))
    # Even seeds: a sparse estimate of a dense ground truth; odd seeds: the other way round.
    gt, est = (dense, sparse) if seed % 2 == 0 else (sparse, dense)
    est = est.transformed(t, s)
    offset = 0.0 if seed < 2 else 0.003
    for mode, correct_scale, do_align in (
        ("sim3", True, True),
        ("se3", False, True),
        ("none", False, False),
    ):
        ref_evo, est_evo = sync.associate_trajectories(
            _to_evo(gt), _to_evo(est), max_diff=0.005, offset_2=offset
        )
        gt_idx, est_idx = associate(gt, est, 0.005, offset)
        assert np.array_equal(ref_evo.timestamps, gt.timestamps[gt_idx])
        assert np.array_equal(est_evo.timestamps, est.timestamps[est_idx])
        # The associated pairs, stamped alike, so that max_diff 0 re-associates them as they are.
        gt_a = gt.subset(gt_idx)
        est_a = Trajectory(gt_a.timestamps, est.poses[est_idx])
        if do_align:
            est_evo.align(ref_evo, correct_scale=correct_scale)
        ape = metrics.APE(metrics.PoseRelation.translation_part)
        ape.process_data((ref_evo, est_evo))
        ours = ate(gt_a, est_a, align=mode, max_diff=0.0)
        for key, value in ape.get_all_statistics().items():
            assert getattr(ours, key) == pytest.approx(value, abs=1e-9), (mode, key)
        for delta in (1, 7):
            rel = rpe(gt_a, est_a, delta, mode, max_diff=0.0)
            for relation, stats in (
                (metrics.PoseRelation.translation_part, rel.trans),
                (metrics.PoseRelation.rotation_angle_deg, rel.rot_deg),
            ):
                metric = metrics.RPE(relation, delta, metrics.Unit.frames)
                metric.process_data((copy.deepcopy(ref_evo), copy.deepcopy(est_evo)))
                for key, value in metric.get_all_statistics().items():
                    assert getattr(stats, key) == pytest.approx(value, abs=1e-8), (mode, key)


def _turning_about_a_pivot(n: int = 120) -> Trajectory:
    """A camera swung by hand: roll/pitch/yaw about a pivot 25 cm behind and below it, which
    itself drifts (without that drift an offset towards the pivot is only a change of scale)."""
    rng = np.random.default_rng(4)
    angles = np.cumsum(rng.normal(0.0, 0.04, (n, 3)), axis=0)
    drift = np.cumsum(rng.normal(0.0, 0.005, (n, 3)), axis=0)
    pivot_in_camera = np.array([0.0, 0.1, -0.25])
    poses = []
    for a, d in zip(angles, drift, strict=True):
        r = Rotation.from_rotvec(a).as_matrix()
        poses.append(make_pose(r, np.array([1.0, 2.0, 1.5]) + d - r @ pivot_in_camera))
    return Trajectory(np.arange(n) / 30.0, np.array(poses))


def test_reference_offset_fit_recovers_a_lever_arm_and_leaves_exact_runs_alone():
    gt = _turning_about_a_pivot()
    lever = np.array([-0.015, 0.06, -0.08])
    moved = gt.poses.copy()
    moved[:, :3, 3] += gt.poses[:, :3, :3] @ lever  # the estimate tracks a point beside the camera
    est = Trajectory(gt.timestamps, moved).transformed(
        make_pose(Rotation.from_rotvec([0.3, -0.2, 1.0]).as_matrix(), np.array([5.0, -1.0, 0.2])),
        0.4,
    )
    fit = fit_reference_offset(gt, est)
    assert fit.ate_before > 0.005  # 1.0 cm
    np.testing.assert_allclose(fit.offset, lever, atol=1e-4)
    assert fit.ate_after < 1e-4
    exact = fit_reference_offset(gt, gt)
    assert np.abs(exact.offset).max() < 1e-9 and exact.ate_after < 1e-9


def test_translation_agreement_tells_sideways_motion_mistaken_for_rotation():
    """An estimate that turns the camera about its own centre (the pivot's sideways swing lost,
    forward motion kept) agrees with the ground truth along z only; a scaled, moved copy agrees
    on every axis."""
    gt = _turning_about_a_pivot()
    moved = gt.transformed(
        make_pose(Rotation.from_rotvec([0.1, 0.5, -0.2]).as_matrix(), np.ones(3)), 3.0
    )
    exact = translation_agreement(gt, moved, step=5)
    np.testing.assert_allclose(exact.correlation, 1.0, atol=1e-9)
    np.testing.assert_allclose(exact.gt_rms, np.sqrt((camera_frame_steps(gt, 5) ** 2).mean(0)))
    steps = camera_frame_steps(gt, 1)
    lost = gt.poses.copy()  # keep each step's forward part only, chained in the estimate
    for i, step in enumerate(steps):
        lost[i + 1, :3, 3] = lost[i, :3, 3] + lost[i, :3, :3] @ np.array([0.0, 0.0, step[2]])
    turned = translation_agreement(gt, Trajectory(gt.timestamps, lost), step=1)
    assert turned.correlation[2] > 0.99
    assert np.all(np.abs(turned.correlation[:2]) < 0.3)
    with pytest.raises(ValueError, match="needs more than"):
        translation_agreement(gt, moved, step=len(gt))


def test_error_by_timescale_tells_drift_from_fast_noise():
    """Drift shows in the slow error only; fast motion replaced by noise gives a fast error near
    the ground truth's own fast motion; an exact estimate has neither."""
    rng = np.random.default_rng(3)
    gt = random_trajectory(rng, 300)
    n = len(gt)
    drift = gt.poses.copy()
    drift[:, :3, 3] += np.linspace(0.0, 1.0, n)[:, None] * np.array([0.2, -0.1, 0.05])
    split = error_by_timescale(gt, Trajectory(gt.timestamps, drift), 30)
    assert split.slow_rms > 0.05 and split.fast_rms < 0.01 * split.slow_rms
    assert split.fast_scale == pytest.approx(1.0, abs=1e-3)
    noisy = gt.poses.copy()
    noisy[:, :3, 3] = np.repeat(gt.positions[::30], 30, axis=0)[:n]  # held, then jumps
    noisy[:, :3, 3] += rng.normal(0.0, 0.02, (n, 3))
    split = error_by_timescale(gt, Trajectory(gt.timestamps, noisy), 30)
    assert split.fast_rms > 0.7 * split.gt_fast_rms
    exact = error_by_timescale(gt, gt, 30)
    assert exact.slow_rms < 1e-12 and exact.fast_rms < 1e-12 and exact.gt_fast_rms > 0.01
    with pytest.raises(ValueError):
        error_by_timescale(gt, gt, 1)
