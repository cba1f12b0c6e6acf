"""The LK head: per-axis factor weights, the shipped checkpoint, its training script, packaging."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest

from mgslam.camera import Intrinsics
from mgslam.data.synthetic_cache import default_sequence
from mgslam.errors import MgslamError
from mgslam.factors.reprojection import PairEdges, pair_quadratics
from mgslam.frontend.flow import LKFlow, make_flow
from mgslam.frontend.patchnet.head import (
    DEFAULT_HEAD,
    N_FEATURES,
    HeadModel,
    LKHeadFlow,
    head_path,
)

ROOT = Path(__file__).resolve().parents[1]
REFERENCE = Path(__file__).with_name("lk_head_reference.json")
FLOW_CONFIG = {"kind": "learned", "weights": "", "head": DEFAULT_HEAD, "lk_window": 13,
               "lk_levels": 1, "head_sigma": 0.5, "head_2d": True}  # fmt: skip


def _edges(weights: np.ndarray) -> PairEdges:
    calib = Intrinsics(fx=500.0, fy=500.0, cx=320.0, cy=240.0, width=640, height=480)
    rng = np.random.default_rng(3)
    pixels = rng.uniform([50, 50], [590, 430], (6, 2))
    return PairEdges(calib, np.arange(6), pixels, pixels + rng.normal(0, 2, (6, 2)), weights, 1.5)


def _state() -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    target = np.eye(4)
    target[:3, 3] = [0.05, -0.02, 0.01]
    return np.eye(4), target, np.full(6, 0.5)


def test_per_axis_weights_equal_to_the_scalar_ones_give_the_same_factor():
    w = np.array([1.0, 0.5, 0.2, 0.9, 0.05, 1.0])
    scalar, both = _edges(w), _edges(np.stack([w, w], axis=1))
    for jac in (False, True):
        a, b = scalar.whitened(*_state(), jacobians=jac), both.whitened(*_state(), jacobians=jac)
        for x, y in zip(a, b, strict=True):
            assert (x is None) == (y is None)
            if x is not None:
                np.testing.assert_allclose(x, y, rtol=1e-12, atol=1e-12)
    qa, qb = pair_quadratics([scalar, both], [_state(), _state()])
    np.testing.assert_allclose(qa.pose, qb.pose, rtol=1e-10)
    assert qa.error == pytest.approx(qb.error)


def test_per_axis_weights_scale_each_axis():
    ones = np.ones(6)
    plain = _edges(np.stack([ones, ones], 1))
    x_only = _edges(np.stack([ones * 0.25, ones], 1))
    res_plain, _, _ = plain.whitened(*_state(), jacobians=False)
    res_x, _, _ = x_only.whitened(*_state(), jacobians=False)
    small = np.hypot(*res_plain.T) <= 1.5  # inside the Huber threshold in both
    np.testing.assert_allclose(res_x[small, 0], 0.5 * res_plain[small, 0])
    np.testing.assert_allclose(res_x[small, 1], res_plain[small, 1])
    with pytest.raises(ValueError, match="weights"):
        _edges(np.stack([ones, -ones], 1))


def _fixed_pair() -> tuple[dict[int, np.ndarray], np.ndarray, np.ndarray]:
    """Two grey images (a smooth random texture shifted by (1.3, -0.6) px) and 12 centres."""
    rng = np.random.default_rng(7)
    base = cv2.GaussianBlur(rng.uniform(0, 255, (120, 160)).astype(np.float32), (0, 0), 2.0)
    base = cv2.normalize(base, None, 0, 255, cv2.NORM_MINMAX)
    shift = np.float32([[1, 0, 1.3], [0, 1, -0.6]])
    moved = cv2.warpAffine(base, shift, (160, 120), flags=cv2.INTER_LINEAR)
    images = {0: base.astype(np.uint8), 1: moved.astype(np.uint8)}
    centres = np.stack(np.meshgrid(np.linspace(30, 130, 4), np.linspace(30, 90, 3)), -1)
    return images, centres.reshape(-1, 2), np.array([1.0, -0.5])


def test_shipped_head_loads_by_name_and_gives_the_reference_outputs():
    flow = make_flow(FLOW_CONFIG)
    assert isinstance(flow, LKHeadFlow) and head_path(DEFAULT_HEAD).is_file()
    images, centres, guess = _fixed_pair()
    n = len(centres)
    result = flow.predict(images, np.zeros(n, int), np.ones(n, int), centres, centres + guess)
    ref = json.loads(REFERENCE.read_text())
    np.testing.assert_allclose(result.targets, ref["targets"], atol=2e-3)
    np.testing.assert_allclose(result.confidence, ref["confidence"], atol=2e-3)
    np.testing.assert_allclose(result.weights, ref["weights"], atol=2e-3)
    # and it tracks the known shift better than a pixel where it is confident
    good = result.confidence > 0.3
    assert good.sum() >= n // 2
    err = result.targets[good] - (centres[good] + [1.3, -0.6])
    assert np.abs(err).max() < 1.0


def test_scalar_path_and_missing_heads():
    flow = make_flow({**FLOW_CONFIG, "head_2d": False})
    images, centres, guess = _fixed_pair()
    n = len(centres)
    result = flow.predict(images, np.zeros(n, int), np.ones(n, int), centres, centres + guess)
    assert result.weights is None and result.confidence.shape == (n,)
    lk = LKFlow().predict(images, np.zeros(n, int), np.ones(n, int), centres, centres)
    assert lk.weights is None
    with pytest.raises(MgslamError, match="no LK head called"):
        make_flow({**FLOW_CONFIG, "head": "absent"})


def test_checkpoint_round_trip(tmp_path: Path):
    rng = np.random.default_rng(0)
    layers = [(rng.normal(size=(N_FEATURES, 8)).astype(np.float32), np.zeros(8, np.float32)),
              (rng.normal(size=(8, 5)).astype(np.float32), np.ones(5, np.float32))]  # fmt: skip
    model = HeadModel(np.zeros(N_FEATURES, np.float32), np.ones(N_FEATURES, np.float32), layers,
                      {"note": "test"})  # fmt: skip
    model.save(tmp_path / "h.npz")
    back = HeadModel.load(tmp_path / "h.npz")
    x = rng.normal(size=(4, N_FEATURES)).astype(np.float32)
    np.testing.assert_allclose(back(x), model(x), rtol=1e-6)
    assert back.meta == {"note": "test"}
    (tmp_path / "bad.npz").write_bytes(b"not a checkpoint")
    with pytest.raises(MgslamError, match="not an LK head"):
        HeadModel.load(tmp_path / "bad.npz")


def test_training_script_runs_three_steps(tmp_path: Path):
    sys.path.insert(0, str(ROOT / "tools"))
    try:
        import train_patchnet
    finally:
        sys.path.pop(0)
    argv = ["--model", "head", "--out", str(tmp_path), "--train-seeds", "5",
            "--heldout-seeds", "6", "--hosts", "1", "--points", "24", "--size", "160x120",
            "--steps", "3", "--batch", "64"]  # fmt: skip
    assert train_patchnet.main(argv) == 0
    rows = (tmp_path / "head_log.csv").read_text().splitlines()
    assert rows[0].startswith("step,loss") and len(rows) == 4
    assert HeadModel.load(tmp_path / "lk_head.npz").meta["steps"] == 3
    assert (tmp_path / "head_last.pt").is_file()


def test_installed_package_finds_the_shipped_head(tmp_path: Path):
    from test_packaging import _install_layout

    site = _install_layout(tmp_path / "site")
    code = (
        "from mgslam.frontend.flow import make_flow\n"
        "from mgslam.frontend.patchnet.head import head_path\n"
        f"f = make_flow({FLOW_CONFIG!r})\n"
        "print(head_path('lk_head'), type(f).__name__)\n"
    )
    env = {**os.environ, "PYTHONPATH": str(site)}
    out = subprocess.run([sys.executable, "-c", code], cwd=tmp_path, env=env,
                         capture_output=True, text=True, timeout=60)  # fmt: skip
    assert out.returncode == 0, out.stderr
    path, kind = out.stdout.split()
    assert Path(path).is_relative_to(site) and kind == "LKHeadFlow"


def test_only_the_patch_network_needs_torch():
    from mgslam.frontend.patchnet import runs_on_torch

    assert not runs_on_torch("lk", FLOW_CONFIG)
    assert not runs_on_torch("learned", FLOW_CONFIG)
    assert not runs_on_torch("learned", {**FLOW_CONFIG, "weights": "my_head.npz"})
    assert runs_on_torch("learned", {**FLOW_CONFIG, "head": "patchnet"})
    assert runs_on_torch("learned", {**FLOW_CONFIG, "weights": "net.pt"})
    assert runs_on_torch("dpvo", {**FLOW_CONFIG, "weights": "dpvo.pth"})


def test_tracking_with_the_lk_head_does_not_import_torch(tmp_path: Path):
    default_sequence()  # a cold cache renders the built-in sequence here, not inside the limit
    code = (
        "import sys\n"
        "from mgslam.cli.main import main\n"
        "main(['run', '--max-frames', '10', '--no-map', '--no-loop', '--quiet', '--flow',"
        f" 'learned', '--out', {str(tmp_path / 'run')!r}])\n"
        "print('torch' in sys.modules)\n"
    )
    out = subprocess.run([sys.executable, "-c", code], cwd=tmp_path, capture_output=True,
                         text=True, timeout=120)  # fmt: skip
    assert out.returncode == 0, out.stderr
    assert out.stdout.split()[-1] == "False"
