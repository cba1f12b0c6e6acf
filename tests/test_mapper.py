"""Gaussian map, mapper, render-guided sampler, PLY output and the render/eval-map commands."""

from __future__ import annotations

import itertools
import json
import shutil
import time
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
import torch

from mgslam.camera import Intrinsics
from mgslam.config import load_config
from mgslam.mapping import budget as budget_module
from mgslam.mapping import training as training_module
from mgslam.mapping.gaussians import GaussianMap
from mgslam.mapping.mapper import Mapper
from mgslam.mapping.ply import read_ply
from mgslam.mapping.render_sampler import RenderGuidedSampler, choose_centres
from mgslam.mapping.seeding import patch_gaussians
from mgslam.mapping.views import render_snapshot

INTR = Intrinsics(60.0, 60.0, 39.5, 29.5, 80, 60)


@pytest.fixture(scope="module")
def sequence(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A tiny synthetic TUM sequence (80x60): the first 8 frames of the 400-frame loop."""
    from mgslam.data.synthetic import camera_path, render_sequence
    from mgslam.trajectory import write_tum

    base = tmp_path_factory.mktemp("seq")
    write_tum(base / "start.tum", camera_path("loop", 400).subset(np.arange(8)))
    return render_sequence(
        base / "tiny", path=base / "start.tum", frames=8, width=80, height=60, progress=False
    )


def _frames(sequence: Path) -> list:
    from mgslam.data.detect import open_sequence

    return list(open_sequence(sequence, width=80, height=60))


def _depth(sequence: Path, i: int) -> np.ndarray:
    import cv2

    path = sorted((sequence / "depth").glob("*.png"))[i]
    return cv2.imread(str(path), cv2.IMREAD_UNCHANGED).astype(np.float64) / 5000.0


def _config(**over: object) -> dict:
    cfg = dict(load_config("default", [], [])["mapping"])
    cfg.update(train_downscale=1, iterations=10, final_iterations=15, final_seconds=0.0)
    cfg.update(mode="dense", seed_stride=4, final_downscale=2, final_fine_fraction=0.25)
    cfg.update(over)
    return cfg


def test_patch_gaussians_back_project_to_their_pixels() -> None:
    pose = np.eye(4)
    pose[:3, 3] = [0.5, -0.2, 1.0]
    centres = np.array([[10.0, 20.0], [70.0, 5.0]])
    inv = np.array([0.5, 0.25])
    image = np.zeros((60, 80, 3), dtype=np.uint8)
    image[20, 10] = [255, 0, 0]
    means, scales, colours = patch_gaussians(centres, inv, pose, INTR, image)
    cam = means.double().numpy() - pose[:3, 3]
    u = INTR.fx * cam[:, 0] / cam[:, 2] + INTR.cx
    v = INTR.fy * cam[:, 1] / cam[:, 2] + INTR.cy
    np.testing.assert_allclose(np.stack([u, v], 1), centres, atol=1e-4)
    np.testing.assert_allclose(cam[:, 2], [2.0, 4.0], atol=1e-5)
    np.testing.assert_allclose(scales[0].numpy(), [2 / 60, 2 / 60, 2 / 60], rtol=1e-5)
    assert colours[0].tolist() == [1.0, 0.0, 0.0]


def test_seed_depths_do_not_float_across_depth_discontinuities() -> None:
    from mgslam.mapping.seeding import interpolate_depth

    rng = np.random.default_rng(0)
    xy = rng.uniform(0, 100, (200, 2))
    depth = np.where(xy[:, 0] < 50, 1.0, 4.0) + 0.01 * xy[:, 1]  # a near box before a wall
    query = rng.uniform(5, 95, (1000, 2))
    between = (2.05, 3.95)
    smooth = interpolate_depth(xy, depth, query)  # plain linear interpolation
    aware = interpolate_depth(xy, depth, query, max_ratio=1.25)
    assert ((smooth > between[0]) & (smooth < between[1])).sum() > 10
    assert ((aware > between[0]) & (aware < between[1])).sum() == 0
    # on one smooth surface both are the linear interpolation of inverse depth
    flat = 2.0 + 0.001 * xy[:, 0]
    np.testing.assert_allclose(
        interpolate_depth(xy, flat, query, 1.25), interpolate_depth(xy, flat, query)
    )


def test_separable_ssim_matches_the_2d_gaussian_window() -> None:
    import torch.nn.functional as F  # noqa: N812

    from mgslam.mapping.losses import ssim

    g = torch.Generator().manual_seed(0)
    a = torch.rand(40, 50, 3, generator=g)
    b = (a + 0.2 * torch.rand(40, 50, 3, generator=g)).clamp(0, 1)
    t = torch.arange(11, dtype=torch.float32) - 5
    w1 = torch.exp(-(t**2) / (2 * 1.5**2))
    w1 = w1 / w1.sum()
    w = (w1[:, None] * w1[None, :]).expand(3, 1, 11, 11)
    x, y = a.permute(2, 0, 1)[None], b.permute(2, 0, 1)[None]

    def blur(z: torch.Tensor) -> torch.Tensor:
        return F.conv2d(z, w, groups=3)

    mx, my = blur(x), blur(y)
    sxx, syy, sxy = blur(x * x) - mx**2, blur(y * y) - my**2, blur(x * y) - mx * my
    c1, c2 = 0.01**2, 0.03**2
    ref = ((2 * mx * my + c1) * (2 * sxy + c2)) / ((mx**2 + my**2 + c1) * (sxx + syy + c2))
    assert float(ssim(a, b)) == pytest.approx(float(ref.mean()), abs=1e-5)
    assert float(ssim(a, a)) == pytest.approx(1.0, abs=1e-5)


def test_follow_poses_moves_anchored_gaussians_rigidly() -> None:
    g = torch.Generator().manual_seed(0)
    m = GaussianMap({})
    m.add(
        torch.randn(30, 3, generator=g) * 0.3 + torch.tensor([0, 0, 2.0]),
        torch.full((30, 3), 0.05),
        torch.rand(30, 3, generator=g),
        anchor=3,
    )
    m.add(torch.tensor([[0.0, 0.0, 5.0]]), torch.full((1, 3), 0.05), torch.ones(1, 3), anchor=4)
    old = {3: np.eye(4), 4: np.eye(4)}
    new_pose = np.eye(4)
    c, s = np.cos(0.3), np.sin(0.3)
    new_pose[:3, :3] = [[c, 0, s], [0, 1, 0], [-s, 0, c]]
    new_pose[:3, 3] = [0.2, 0.1, -0.3]
    snap = m.snapshot()
    first = m.anchor == 3
    for k in ("means", "quats", "scales", "opacities", "colours"):
        setattr(snap, k, getattr(snap, k)[first])
    before = render_snapshot(snap, old[3], INTR)
    moved = m.follow_poses(old, {3: new_pose, 4: np.eye(4)})
    assert moved == 30
    assert m.params["means"][-1].tolist() == [0.0, 0.0, 5.0]  # anchor 4 did not move
    m.keep(m.anchor == 3)
    after = render_snapshot(m.snapshot(), new_pose, INTR)  # seen from the moved keyframe
    torch.testing.assert_close(after.rgb, before.rgb, atol=1e-4, rtol=0)


def test_ply_round_trip(tmp_path: Path) -> None:
    m = GaussianMap({})
    m.add(torch.randn(5, 3), torch.rand(5, 3) * 0.1 + 0.01, torch.rand(5, 3), anchor=0)
    m.save_ply(str(tmp_path / "map.ply"))
    header = (tmp_path / "map.ply").read_bytes().split(b"end_header")[0].decode()
    assert "property float f_dc_0" in header and "property float rot_3" in header
    p = read_ply(tmp_path / "map.ply")
    np.testing.assert_allclose(p["means"], m.params["means"].numpy(), rtol=1e-6)
    np.testing.assert_allclose(p["colours"], m.params["colours"].numpy(), atol=1e-6)
    np.testing.assert_allclose(p["log_scales"], m.params["log_scales"].numpy(), rtol=1e-6)
    np.testing.assert_allclose(p["opacity_logits"], 0.0, atol=1e-6)
    (tmp_path / "bad.ply").write_bytes(b"ply\nformat ascii 1.0\nend_header\n")
    from mgslam.errors import MgslamError

    with pytest.raises(MgslamError, match="bad.ply"):
        read_ply(tmp_path / "bad.ply")


def test_choose_centres_takes_the_worst_pixels_spread_over_cells() -> None:
    rng = np.random.default_rng(0)
    error = rng.random((60, 80)) * 0.1
    error[30, 40] = 5.0
    error[31, 41] = 4.0  # suppressed: next to the first
    error[10, 70] = 3.0
    pts = choose_centres(error, 12, cells=(4, 3), radius=3, border=2)
    assert len(pts) == 12
    got = {tuple(p) for p in pts.astype(int).tolist()}
    assert (40, 30) in got and (70, 10) in got and (41, 31) not in got
    assert pts[:, 0].min() >= 2 and pts[:, 1].min() >= 2
    cells = {(int(x) // 20, int(y) // 20) for x, y in pts}
    assert len(cells) == 12  # one per cell
    d = np.linalg.norm(pts[:, None] - pts[None], axis=2) + np.eye(12) * 99
    assert d.min() > 3


def test_render_sampler_falls_back_without_a_map() -> None:
    calls = []

    def no_map(pose: np.ndarray, k: int) -> None:
        calls.append(k)
        return None

    sampler = RenderGuidedSampler(no_map, border=4, downscale=2)
    image = np.random.default_rng(0).integers(0, 255, (60, 80, 3), dtype=np.uint8)
    assert sampler.sample(image, 10).shape == (10, 2)  # no pose: random
    assert sampler.sample(image, 10, pose=np.eye(4)).shape == (10, 2)
    assert calls == [2] and sampler.guided == 0


def test_mapper_trains_from_patches_and_samples_where_it_is_worst(
    sequence: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    frames = _frames(sequence)
    mapper = Mapper(_config(), frames[0].intrinsics, threaded=True)
    rng = np.random.default_rng(0)
    poses = {}
    for i in (0, 3, 6):
        f = frames[i]
        centres = np.stack([rng.uniform(4, 75, 96), rng.uniform(4, 55, 96)], 1)
        d = _depth(sequence, i)[
            np.round(centres[:, 1]).astype(int), np.round(centres[:, 0]).astype(int)
        ]
        poses[i] = f.gt_pose
        mapper.submit(i, f.timestamp, f.image, centres, 1.0 / d, dict(poses))
        if i == 0:  # let the worker train one window (keyframes still queued at the end are
            for _ in range(600):  # only added: the final refinement trains them)
                if mapper.stats.window_updates:
                    break
                time.sleep(0.1)
    mapper.finish()
    s = mapper.summary()
    assert s["keyframes"] == 3 and s["gaussians"] > 500 and s["window_updates"] >= 1
    assert s["final_steps"] == 15 and s["keyframe_psnr"] > 18.0
    # a refinement budget in seconds: it stops on time, coarse phase then full resolution
    # (on a clock of its own that a step moves 0.1 s on: the bound holds on any machine)
    before = mapper.stats.final_steps
    clock = itertools.count()
    fake = SimpleNamespace(perf_counter=lambda: next(clock) / 10)
    monkeypatch.setattr(budget_module, "time", fake)
    monkeypatch.setattr(training_module, "time", fake)
    mapper.refine(0, seconds=1.0)
    monkeypatch.undo()
    assert 0 < mapper.stats.final_steps - before <= 10
    # a frame it never saw renders close to the image
    out = render_snapshot(mapper.snapshot(), frames[4].gt_pose, frames[4].intrinsics)
    from mgslam.mapping.losses import psnr

    image = torch.as_tensor(frames[4].image, dtype=torch.float32) / 255
    assert psnr(out.rgb.clamp(0, 1), image) > 16.0
    # render-guided sampling picks centres where the rendering is off
    sampler = RenderGuidedSampler(mapper.render_rgb, border=4, cells=(4, 3), radius=2, downscale=1)
    spoiled = frames[4].image.copy()
    spoiled[10:20, 10:20] = 255 - spoiled[10:20, 10:20]
    pts = sampler.sample(spoiled, 24, pose=frames[4].gt_pose)  # two per cell
    assert sampler.guided == 1
    inside = (pts[:, 0] >= 10) & (pts[:, 0] < 20) & (pts[:, 1] >= 10) & (pts[:, 1] < 20)
    assert inside.sum() >= 2  # both of its cell


def test_final_refinement_learning_rates_decay_across_both_phases(
    sequence: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    frames = _frames(sequence)
    cfg = _config(iterations=0, final_lr_start=2.0, final_lr_end=0.5)
    mapper = Mapper(cfg, frames[0].intrinsics, threaded=False)
    rng = np.random.default_rng(0)
    f = frames[0]
    centres = np.stack([rng.uniform(4, 75, 64), rng.uniform(4, 55, 64)], 1)
    mapper.submit(0, f.timestamp, f.image, centres, np.full(64, 0.5), {0: f.gt_pose})
    factors: list[float] = []
    step = GaussianMap.step
    monkeypatch.setattr(
        GaussianMap, "step", lambda self, lr_scale=1.0: (factors.append(lr_scale), step(self))
    )
    mapper.finish()
    assert len(factors) == 15  # 11 steps at 1/2 resolution, then 4 at full resolution
    assert factors[0] == pytest.approx(2.0)
    assert all(a > b for a, b in zip(factors, factors[1:], strict=False))
    assert factors[11] == pytest.approx(2.0 * 0.25**0.75)  # the fine phase goes on from there
    assert 0.5 < factors[-1] < 0.5 * 4 ** (1 / 4) + 1e-9


def test_render_and_eval_map_commands(sequence: Path, tmp_path: Path) -> None:
    from mgslam.cli.main import main
    from mgslam.trajectory import Trajectory, write_tum

    frames = _frames(sequence)
    run = tmp_path / "run"
    run.mkdir()
    mapper = Mapper(
        _config(final_iterations=10, iterations=5), frames[0].intrinsics, threaded=False
    )
    d = _depth(sequence, 0)
    ys, xs = np.mgrid[4:56:6, 4:76:6]
    centres = np.stack([xs.ravel(), ys.ravel()], 1).astype(float)
    mapper.submit(
        0,
        frames[0].timestamp,
        frames[0].image,
        centres,
        1.0 / d[ys.ravel(), xs.ravel()],
        {0: frames[0].gt_pose},
    )
    mapper.finish()
    mapper.save(str(run / "map.ply"))
    stamps = np.array([f.timestamp for f in frames])
    write_tum(run / "trajectory.tum", Trajectory(stamps, np.stack([f.gt_pose for f in frames])))
    write_tum(run / "keyframes.tum", Trajectory(stamps[:1], frames[0].gt_pose[None]))
    intr = frames[0].intrinsics
    summary = {
        "input": {
            "path": str(sequence),
            "kind": "tum",
            "width": 80,
            "height": 60,
            "stride": 1,
            "max_frames": 0,
            "intrinsics": intr.vector.tolist(),
        }
    }
    (run / "summary.json").write_text(json.dumps(summary))
    assert main(["render", str(run), "--every", "3", "--out", str(tmp_path / "r"), "--quiet"]) == 0
    assert len(list((tmp_path / "r").glob("*.png"))) == 3
    out = tmp_path / "m.json"
    assert main(["eval-map", str(run), "--every", "2", "--json", str(out)]) == 0
    res = json.loads(out.read_text())
    assert res["all"]["frames"] == 4 and res["keyframes"]["frames"] == 1
    assert res["keyframes"]["psnr"] > res["non_keyframes"]["psnr"] - 5  # the trained view
    assert 0 < res["all"]["ssim"] <= 1
    # a run without a map: one line naming the folder
    shutil.move(run / "map.ply", tmp_path / "map.ply")
    assert main(["eval-map", str(run)]) == 2
