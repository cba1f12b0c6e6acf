"""The map's per-keyframe cameras (exposure, pose correction) and its density control."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
import torch

from mgslam.camera import Intrinsics
from mgslam.mapping.cameras import CameraParams, apply_exposure, nearest_index, small_se3
from mgslam.mapping.density import DensityConfig, DensityControl, anisotropy_penalty
from mgslam.mapping.gaussians import GaussianMap
from mgslam.mapping.rasterizer import render

INTR = Intrinsics(60.0, 60.0, 31.5, 23.5, 64, 48)


def test_small_se3_is_rodrigues() -> None:
    xi = torch.tensor([0.1, -0.2, 0.05, 0.3, -0.1, 0.2], dtype=torch.float64)
    t = small_se3(xi).numpy()
    rot, _ = cv2.Rodrigues(xi[:3].numpy())
    assert np.allclose(t[:3, :3], rot, atol=1e-12)
    assert np.allclose(t[:3, 3], xi[3:].numpy())
    assert np.allclose(small_se3(torch.zeros(6, dtype=torch.float64)).numpy(), np.eye(4))


def test_small_se3_gradient_is_finite_at_zero() -> None:
    xi = torch.zeros(6, dtype=torch.float64, requires_grad=True)
    (small_se3(xi) @ torch.ones(4, dtype=torch.float64)).sum().backward()
    assert torch.isfinite(xi.grad).all()
    assert xi.grad.abs().sum() > 0


@pytest.mark.parametrize("mode", ["image", "channel"])
def test_exposure_learns_a_gain_and_bias(mode: str) -> None:
    rng = np.random.default_rng(0)
    rgb = torch.as_tensor(rng.uniform(0.1, 0.7, (16, 16, 3)), dtype=torch.float32)
    gain = torch.tensor([1.3, 1.3, 1.3]) if mode == "image" else torch.tensor([1.3, 0.9, 1.1])
    target = rgb * gain + 0.05
    cams = CameraParams(exposure=mode, refine_poses=False, lr_exposure=0.02)
    cams.add(7, 0.0)
    for _ in range(400):
        cams.leaves()
        loss = ((cams.expose(rgb, 7) - target) ** 2).mean()
        loss.backward()
        cams.step()
    gains, biases = cams.gains_biases()
    assert np.allclose(gains[0], gain.numpy(), atol=0.03)
    assert np.allclose(biases[0], 0.05, atol=0.02)
    assert cams.records()[0]["frame"] == 7


def test_exposure_prior_pulls_towards_identity() -> None:
    cams = CameraParams(exposure="channel", refine_poses=True)
    cams.add(0, 0.0)
    cams.set_exposure(0, np.array([1.5, 1.5, 1.5]), np.array([0.1, 0.1, 0.1]))
    assert float(cams.prior([0], 1.0, 0.0)) > 0
    assert float(cams.prior([0], 0.0, 1.0)) == 0.0
    assert float(cams.prior([99], 1.0, 1.0)) == 0.0  # unknown views add nothing


def test_pose_correction_round_trip() -> None:
    cams = CameraParams(exposure="none", refine_poses=True, lr_rotation=1e-3, lr_translation=1e-3)
    cams.unit = 2.0
    cams.add(3, 0.5)
    pose = np.eye(4)
    pose[:3, 3] = [1.0, 2.0, 3.0]
    corr = small_se3(torch.tensor([0.02, -0.01, 0.03, 0.05, 0.0, -0.02], dtype=torch.float64))
    cams.set_correction(3, corr.numpy())
    refined = cams.refined_pose(3, pose)
    assert np.allclose(refined, pose @ np.linalg.inv(corr.numpy()), atol=1e-9)
    view = cams.viewmat(3, pose).double().numpy()
    assert np.allclose(view, np.linalg.inv(refined), atol=1e-5)


def _plane_map(n: int = 24, relief: float = 0.0) -> GaussianMap:
    """A textured plane at z = 2 (``relief``: random depths 2 +- relief) in front of a camera at
    the origin."""
    rng = np.random.default_rng(1)
    xs, ys = np.meshgrid(np.linspace(-1, 1, n), np.linspace(-0.75, 0.75, n))
    zs = 2.0 + rng.uniform(-relief, relief, xs.shape)
    means = torch.as_tensor(np.stack([xs * zs / 2, ys * zs / 2, zs], -1).reshape(-1, 3))
    colours = torch.as_tensor(rng.uniform(0, 1, (n * n, 3)))
    gmap = GaussianMap({"means": 0.0, "quats": 0.0, "log_scales": 0.0, "opacity_logits": 0.0})
    gmap.add(means.float(), torch.full((n * n, 3), 0.05), colours.float(), 0, opacity=0.95)
    return gmap


def _render(gmap: GaussianMap, viewmat: torch.Tensor) -> torch.Tensor:
    act = gmap.activated()
    K = torch.as_tensor(INTR.K, dtype=torch.float32)  # noqa: N806
    return render(**act, viewmat=viewmat, K=K, width=INTR.width, height=INTR.height).rgb


def test_pose_refinement_recovers_a_shifted_camera() -> None:
    gmap = _plane_map(relief=1.0)  # depth variation: a shift is no turn
    true_pose = np.eye(4)
    with torch.no_grad():
        target = _render(gmap, torch.eye(4))
    start = true_pose.copy()
    start[:3, 3] = [0.04, -0.03, 0.0]  # the tracker's pose, a few pixels off
    cams = CameraParams(exposure="none", refine_poses=True, lr_rotation=2e-3, lr_translation=4e-3)
    cams.add(0, 0.0)
    before = float(((_render(gmap, cams.viewmat(0, start).detach()) - target) ** 2).mean())
    for _ in range(60):
        cams.leaves()
        loss = ((_render(gmap, cams.viewmat(0, start)) - target) ** 2).mean()
        loss.backward()
        cams.step()
    refined = cams.refined_pose(0, start)
    after = float(((_render(gmap, cams.viewmat(0, start).detach()) - target) ** 2).mean())
    assert after < 0.3 * before
    assert np.linalg.norm(refined[:3, 3] - true_pose[:3, 3]) < 0.4 * np.linalg.norm(start[:3, 3])


def test_nearest_index() -> None:
    assert nearest_index([0.0, 1.0, 2.0], 1.4) == 1
    assert nearest_index([0.0, 1.0, 2.0], 9.0) == 2


def test_apply_exposure_image_mode_uses_one_gain() -> None:
    rgb = torch.full((2, 2, 3), 0.5)
    params = torch.tensor([np.log(2.0), 5.0, 5.0, 0.1, 9.0, 9.0], dtype=torch.float32)
    assert torch.allclose(apply_exposure(rgb, params, "image"), torch.full((2, 2, 3), 1.1))


def _with_gradients(gmap: GaussianMap, value: float) -> None:
    gmap.leaves()
    gmap.params["means"].grad = torch.full_like(gmap.params["means"], value)


def test_density_clones_small_and_splits_large_hot_gaussians() -> None:
    gmap = _plane_map(4)  # 16 Gaussians of scale 0.05
    with torch.no_grad():
        gmap.params["log_scales"][:8] = np.log(0.5)  # 8 large ones
    control = DensityControl(DensityConfig(grad_threshold=1e-3, clone_scale=0.1, cap=1000))
    _with_gradients(gmap, 0.01)
    control.accumulate(gmap, torch.eye(4), INTR.fx, INTR.width)
    control.round(gmap, scene_depth=2.0)  # clone below 0.2, remove above 1.0
    assert control.stats.cloned == 8 and control.stats.split == 8
    assert len(gmap) == 32
    large = torch.exp(gmap.params["log_scales"]).max(1).values > 0.2
    assert int(large.sum()) == 16  # split children: 1/1.6 of 0.5
    assert torch.allclose(torch.exp(gmap.params["log_scales"][large]), torch.tensor(0.5 / 1.6))


def test_density_keeps_cold_gaussians_and_holds_the_cap() -> None:
    gmap = _plane_map(6)
    control = DensityControl(DensityConfig(grad_threshold=1.0, cap=20))
    _with_gradients(gmap, 1e-6)
    control.accumulate(gmap, torch.eye(4), INTR.fx, INTR.width)
    control.round(gmap, scene_depth=2.0)
    assert control.stats.cloned == 0 and control.stats.split == 0
    assert len(gmap) == 20 and control.stats.pruned_cap == 16


def test_density_prunes_transparent_and_oversized() -> None:
    gmap = _plane_map(4)
    with torch.no_grad():
        gmap.params["opacity_logits"][:3] = -10.0
        gmap.params["log_scales"][3:5] = np.log(5.0)
    control = DensityControl(DensityConfig(max_scale=0.5, cap=1000))
    control.round(gmap, scene_depth=2.0, densify=False)
    assert control.stats.pruned_transparent == 3 and control.stats.pruned_large == 2
    assert len(gmap) == 11


def test_anisotropy_penalty_only_above_the_ratio() -> None:
    scales = torch.tensor([[1.0, 1.0, 1.0], [1.0, 1.0, 0.01]])
    assert float(anisotropy_penalty(scales[:1], 10.0)) == 0.0
    assert float(anisotropy_penalty(scales, 10.0)) == pytest.approx(90.0 / 2)
