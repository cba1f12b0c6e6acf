"""The torch Gaussian rasterizer against the brute-force per-pixel reference."""

from __future__ import annotations

import pytest
import torch

from mgslam.mapping.rasterizer import (
    MIN_FILL,
    _chunks,
    gsplat_available,
    project_gaussians,
    render,
)
from mgslam.mapping.reference import render_reference

W, H = 40, 30


def _scene(n: int = 40, seed: int = 0) -> dict:
    dtype = torch.float64
    g = torch.Generator().manual_seed(seed)
    means = torch.randn(n, 3, generator=g, dtype=dtype) * 0.5
    means[:, 2] += 3.0
    return {
        "means": means,
        "quats": torch.randn(n, 4, generator=g, dtype=dtype),
        "scales": torch.rand(n, 3, generator=g, dtype=dtype) * 0.2 + 0.02,
        "opacities": torch.rand(n, generator=g, dtype=dtype) * 0.9 + 0.05,
        "colours": torch.rand(n, 3, generator=g, dtype=dtype),
        "background": torch.tensor([0.1, 0.2, 0.3], dtype=dtype),
    }


def _camera(dtype: torch.dtype = torch.float64) -> tuple[torch.Tensor, torch.Tensor]:
    K = torch.tensor([[40.0, 0, 19.5], [0, 40.0, 14.5], [0, 0, 1]], dtype=dtype)  # noqa: N806
    view = torch.eye(4, dtype=dtype)
    view[:3, 3] = torch.tensor([0.05, -0.1, 0.2], dtype=dtype)
    return view, K


def _run(fn, scene: dict, **kw) -> tuple:
    params = {k: v.clone().requires_grad_(True) for k, v in scene.items()}
    view, K = _camera(scene["means"].dtype)  # noqa: N806
    out = fn(
        params["means"], params["quats"], params["scales"], params["opacities"],
        params["colours"], view, K, W, H, params["background"], **kw,
    )  # fmt: skip
    g = torch.Generator().manual_seed(1)
    loss = (
        (out.rgb * torch.randn(out.rgb.shape, generator=g, dtype=out.rgb.dtype)).sum()
        + 0.1 * (out.depth * torch.randn(out.depth.shape, generator=g, dtype=out.rgb.dtype)).sum()
        + (out.alpha * torch.randn(out.alpha.shape, generator=g, dtype=out.rgb.dtype)).sum()
    )
    loss.backward()
    return out, {k: p.grad for k, p in params.items()}


@pytest.mark.parametrize("tile", [4, 8, 16])
def test_forward_and_gradients_match_reference(tile: int) -> None:
    scene = _scene()
    out, grads = _run(lambda *a: render(*a, tile_size=tile), scene)
    ref, ref_grads = _run(render_reference, scene)
    assert out.alpha.max() > 0.5  # the scene covers the image
    for a, b in zip(out, ref, strict=True):
        torch.testing.assert_close(a, b, rtol=1e-9, atol=1e-9)
    for k in grads:
        assert ref_grads[k].abs().max() > 0, k
        torch.testing.assert_close(grads[k], ref_grads[k], rtol=1e-7, atol=1e-8, msg=k)


def test_float32_close_to_reference() -> None:
    # single precision on both sides: the 1/255 cut and 0.99 clamp must flip alike
    scene = {k: v.float() for k, v in _scene().items()}
    out, grads = _run(render, scene)
    ref, ref_grads = _run(render_reference, scene)
    torch.testing.assert_close(out.rgb, ref.rgb, rtol=0, atol=1e-5)
    for k in grads:
        scale = ref_grads[k].abs().max()
        assert (grads[k] - ref_grads[k]).abs().max() < 1e-4 * scale, k


def test_single_gaussian_centre_and_culling() -> None:
    dtype = torch.float64
    view, K = _camera(dtype)  # noqa: N806
    view = torch.eye(4, dtype=dtype)
    means = torch.tensor([[0.0, 0.0, 2.0], [0.0, 0.0, -2.0]], dtype=dtype)  # one behind
    quats = torch.tensor([[1.0, 0, 0, 0]] * 2, dtype=dtype)
    scales = torch.full((2, 3), 0.05, dtype=dtype)
    opac = torch.tensor([0.6, 0.9], dtype=dtype)
    cols = torch.tensor([[1.0, 0.5, 0.25], [0.0, 1.0, 0.0]], dtype=dtype)
    K[0, 2], K[1, 2] = 20.0, 15.0  # the mean projects onto pixel (20, 15)
    out = render(means, quats, scales, opac, cols, view, K, W, H)
    assert out.alpha[15, 20].item() == pytest.approx(0.6)
    assert out.rgb[15, 20].tolist() == pytest.approx([0.6, 0.3, 0.15])
    assert out.depth[15, 20].item() == pytest.approx(2.0)
    proj = project_gaussians(means, quats, scales, view, K, W, H)
    assert proj.visible.tolist() == [True, False]
    # 2D covariance: (f s / z)^2 + 0.3 low-pass
    assert proj.cov2d[0, 0].item() == pytest.approx((40 * 0.05 / 2) ** 2 + 0.3)
    far = render(
        means[1:],
        quats[1:],
        scales[1:],
        opac[1:],
        cols[1:],
        view,
        K,
        W,
        H,
        torch.tensor([0.2, 0.3, 0.4], dtype=dtype),
    )
    assert far.alpha.abs().max() == 0
    assert far.rgb[0, 0].tolist() == pytest.approx([0.2, 0.3, 0.4])


@pytest.mark.skipif(not gsplat_available(), reason="gsplat with CUDA is not available")
def test_gsplat_path_agrees_with_torch() -> None:  # pragma: no cover - needs a GPU
    scene = {k: v.float() for k, v in _scene().items()}
    view, K = _camera(torch.float32)  # noqa: N806
    args = [scene[k] for k in ("means", "quats", "scales", "opacities", "colours")]
    cpu = render(*args, view, K, W, H, scene["background"], backend="torch")
    gpu = render(
        *[a.cuda() for a in args],
        view.cuda(),
        K.cuda(),
        W,
        H,
        scene["background"].cuda(),
        backend="gsplat",
    )
    torch.testing.assert_close(gpu.rgb.cpu(), cpu.rgb, rtol=0, atol=2e-3)
    torch.testing.assert_close(gpu.alpha.cpu(), cpu.alpha, rtol=0, atol=2e-3)


def test_chunks_cover_each_occupied_tile_once_with_bounded_padding():
    count = torch.tensor([0, 5, 40, 33, 1, 0, 12, 10, 9, 40, 7, 2, 31])
    budget = 100
    chunks = _chunks(count, budget)
    tiles = torch.cat(chunks)
    assert sorted(tiles.tolist()) == torch.nonzero(count).flatten().tolist()
    for chunk in chunks:
        c = count[chunk]
        assert c[0] == c.max() and bool((c >= MIN_FILL * c[0]).all())
        assert len(chunk) == 1 or len(chunk) * int(c[0]) <= budget
    # the budget parts the two 40s from 33 and 31; the fill bound parts 12 and 10 from 9 (at half
    # of the largest, 12, 10, 9 and 7 would share a block)
    assert [count[ch].tolist() for ch in chunks[:3]] == [[40, 40], [33, 31], [12, 10]]
    assert not any({12, 9} <= set(count[ch].tolist()) for ch in chunks)


@pytest.fixture(scope="module")
def native_module():
    from mgslam.mapping import native

    if native.load(report=False) is None:
        pytest.skip(f"the C++ compositor does not build here: {native.unavailable_reason()}")
    return native


@pytest.mark.parametrize("tile", [4, 8, 16])
def test_native_compositor_matches_torch(native_module, tile: int) -> None:
    scene = {k: v.float() for k, v in _scene(n=200, seed=tile).items()}
    assert native_module.compositor(scene["colours"], None) is native_module.NativeComposite
    out_c, grads_c = _run(render, scene, tile_size=tile)  # auto: the C++ compositor
    out_t, grads_t = _run(render, scene, tile_size=tile, backend="torch")
    for a, b in zip(out_c, out_t, strict=True):
        torch.testing.assert_close(a, b, atol=2e-5, rtol=1e-4)
    for k, g in grads_t.items():
        assert g.abs().max() > 0, k
        torch.testing.assert_close(grads_c[k], g, atol=1e-4 * float(g.abs().max()), rtol=1e-3)


def test_native_compositor_can_be_turned_off(monkeypatch: pytest.MonkeyPatch) -> None:
    from mgslam.mapping import native

    monkeypatch.setenv("MGSLAM_NATIVE", "0")
    assert native._build() == (None, "MGSLAM_NATIVE=0")
    monkeypatch.setattr(native, "_state", {"module": None, "reason": "MGSLAM_NATIVE=0"})
    fallback = object()
    assert native.compositor(torch.zeros(2, 3), fallback) is fallback
    scene = {k: v.float() for k, v in _scene().items()}
    out, _ = _run(render, scene)  # the torch compositor, unchanged
    torch.testing.assert_close(out.rgb, _run(render, scene, backend="torch")[0].rgb)


def test_native_tile_lists_match_the_torch_sort(native_module) -> None:
    from mgslam.mapping.rasterizer import _bin

    scene = {k: v.float() for k, v in _scene(n=300, seed=3).items()}
    view, K = _camera(torch.float32)  # noqa: N806
    proj = project_gaussians(scene["means"], scene["quats"], scene["scales"], view, K, W, H)
    for tile in (4, 8):
        fast = _bin(proj, scene["opacities"], W, H, tile, 1 << 12, native=True)
        slow = _bin(proj, scene["opacities"], W, H, tile, 1 << 12, native=False)
        assert len(slow.gauss) > 300
        for name in ("gauss", "start", "count"):
            assert torch.equal(getattr(fast, name), getattr(slow, name)), name
