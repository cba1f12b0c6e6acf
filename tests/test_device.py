"""``run.device`` / ``--device``: the device the mapper, rasterizer and patch network run on."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from mgslam import device as device_module
from mgslam.camera import Intrinsics
from mgslam.config import load_config
from mgslam.device import resolve_device
from mgslam.errors import MgslamError
from mgslam.mapping.mapper import Mapper

INTR = Intrinsics(60.0, 60.0, 39.5, 29.5, 80, 60)


def test_auto_picks_cuda_only_where_torch_sees_it(monkeypatch: pytest.MonkeyPatch) -> None:
    assert resolve_device("cpu") == torch.device("cpu")
    monkeypatch.setattr(device_module, "cuda_available", lambda: False)
    assert resolve_device("auto") == torch.device("cpu")
    monkeypatch.setattr(device_module, "cuda_available", lambda: True)
    assert resolve_device("auto") == torch.device("cuda")
    with pytest.raises(MgslamError):
        resolve_device("tpu")


def test_cuda_without_cuda_is_refused_in_one_line(
    monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str], tmp_path: Path
) -> None:
    from mgslam.cli.main import main

    monkeypatch.setattr(device_module, "cuda_available", lambda: False)
    status = main(["run", "--device", "cuda", "--no-map", "--max-frames", "2",
                   "--out", str(tmp_path / "run")])  # fmt: skip
    err = capsys.readouterr().err.strip()
    assert status == 2 and len(err.splitlines()) == 1 and "cuda" in err
    assert not (tmp_path / "run").exists()  # refused before anything was read or written


def _scene(rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    image = rng.integers(0, 255, (60, 80, 3), dtype=np.uint8)
    centres = np.stack([rng.uniform(4, 75, 200), rng.uniform(4, 55, 200)], 1)
    return image, centres, np.full(200, 0.5)


@pytest.mark.parametrize("mode", ["paper", "dense"])
def test_mapper_on_a_device_and_its_modes(mode: str) -> None:
    """The device code path with ``device=cpu`` (the one CUDA takes, tensors placed
    explicitly); paper mode makes Gaussians from the patches only."""
    cfg = dict(load_config("default", [], [])["mapping"])
    cfg.update(mode=mode, train_downscale=1, iterations=2, final_iterations=2, final_seconds=0.0)
    mapper = Mapper(cfg, INTR, threaded=False, device=resolve_device("cpu"))
    image, centres, inv = _scene(np.random.default_rng(0))
    mapper.submit(0, 0.0, image, centres, inv, {0: np.eye(4)})
    mapper.finish()
    s = mapper.summary()
    assert s["patch_gaussians"] == 200 and s["final_steps"] == 2
    assert (s["seed_gaussians"] == 0) == (mode == "paper")
    assert all(v.device == mapper.device for v in mapper.map.params.values())
    rgb = mapper.render_rgb(np.eye(4))
    assert isinstance(rgb, np.ndarray) and rgb.shape == (60, 80, 3)


def test_torch_threads_are_set_per_block_and_restored() -> None:
    from mgslam.device import torch_threads

    before = torch.get_num_threads()
    with torch_threads(1):
        assert torch.get_num_threads() == 1
    assert torch.get_num_threads() == before
    with torch_threads(0):  # 0: left as it is
        assert torch.get_num_threads() == before


def test_mapper_trains_with_its_threads(monkeypatch: pytest.MonkeyPatch) -> None:
    """``mapping.threads`` holds for window training on a CPU (two torch threads beside the
    tracker on a busy two-core machine made steps ~10x slower), ``mapping.final_threads`` for
    the final refinement, which runs after tracking."""
    import mgslam.mapping.training as training_module

    seen: list[int] = []
    real = training_module.render

    def spy(*args: object, **kwargs: object) -> object:
        seen.append(torch.get_num_threads())
        return real(*args, **kwargs)

    monkeypatch.setattr(training_module, "render", spy)
    cfg = dict(load_config("default", [], [])["mapping"])
    assert cfg["threads"] == 1 and cfg["final_threads"] == 0
    cfg.update(
        train_downscale=1, iterations=2, final_iterations=2, final_seconds=0.0, final_threads=2
    )
    before = torch.get_num_threads()
    mapper = Mapper(cfg, INTR, threaded=False)
    image, centres, inv = _scene(np.random.default_rng(0))
    mapper.submit(0, 0.0, image, centres, inv, {0: np.eye(4)})
    window = list(seen)
    seen.clear()
    mapper.finish()
    assert len(window) >= 2 and set(window) == {1}
    assert len(seen) >= 2 and set(seen) == {2}
    assert torch.get_num_threads() == before


def test_patch_network_takes_the_device() -> None:
    from mgslam.frontend.patchnet.learned_flow import LearnedFlow
    from mgslam.frontend.patchnet.network import PatchNet, PatchNetConfig

    net = PatchNet(PatchNetConfig(dim=16, feature_dim=8, encoder_dim=8, radius=1))
    flow = LearnedFlow(net, device=resolve_device("cpu"))
    rng = np.random.default_rng(0)
    images = {0: rng.integers(0, 255, (64, 64, 3), dtype=np.uint8),
              1: rng.integers(0, 255, (64, 64, 3), dtype=np.uint8)}  # fmt: skip
    centres = np.array([[20.0, 20.0], [40.0, 30.0]])
    out = flow.predict(images, np.array([0, 0]), np.array([1, 1]), centres, centres)
    assert out.targets.shape == (2, 2) and np.isfinite(out.targets).all()
