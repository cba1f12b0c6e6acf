"""The learned patch network: DPVO-compatible parameters, plain-torch ops, the flow adapter."""

from __future__ import annotations

from collections import OrderedDict
from pathlib import Path

import numpy as np
import pytest
import torch

from mgslam.errors import MgslamError
from mgslam.frontend.flow import make_flow
from mgslam.frontend.patchnet import blocks
from mgslam.frontend.patchnet.checkpoint import load_checkpoint, save_checkpoint
from mgslam.frontend.patchnet.correlation import correlate, patch_grid, sample
from mgslam.frontend.patchnet.learned_flow import LearnedFlow
from mgslam.frontend.patchnet.network import PatchNet, PatchNetConfig

# DPVO's released dpvo.pth after stripping "module." (and dropping update.lmbda), read off
# dpvo/net.py (VONet: patchify.fnet/inet = BasicEncoder4, update = Update(p=3), DIM = 384).
_ENCODER = [  # (key, shape) of BasicEncoder4 with DIM=32; "OUT" = output_dim
    ("conv1.weight", (32, 3, 7, 7)),
    ("conv1.bias", (32,)),
    *[
        (f"layer1.{b}.{c}.{p}", (32, 32, 3, 3) if p == "weight" else (32,))
        for b in (0, 1)
        for c in ("conv1", "conv2")
        for p in ("weight", "bias")
    ],
    ("layer2.0.conv1.weight", (64, 32, 3, 3)),
    ("layer2.0.conv1.bias", (64,)),
    ("layer2.0.conv2.weight", (64, 64, 3, 3)),
    ("layer2.0.conv2.bias", (64,)),
    ("layer2.0.downsample.0.weight", (64, 32, 1, 1)),
    ("layer2.0.downsample.0.bias", (64,)),
    ("layer2.1.conv1.weight", (64, 64, 3, 3)),
    ("layer2.1.conv1.bias", (64,)),
    ("layer2.1.conv2.weight", (64, 64, 3, 3)),
    ("layer2.1.conv2.bias", (64,)),
    ("conv2.weight", ("OUT", 64, 1, 1)),
    ("conv2.bias", ("OUT",)),
]
_SQ = (384, 384)
_V = (384,)
_UPDATE = {
    "c1.0.weight": _SQ, "c1.0.bias": _V, "c1.2.weight": _SQ, "c1.2.bias": _V,
    "c2.0.weight": _SQ, "c2.0.bias": _V, "c2.2.weight": _SQ, "c2.2.bias": _V,
    "norm.weight": _V, "norm.bias": _V,
    **{f"agg_{a}.{m}.{p}": _SQ if p == "weight" else _V
       for a in ("kk", "ij") for m in "fgh" for p in ("weight", "bias")},
    "gru.0.weight": _V, "gru.0.bias": _V, "gru.2.weight": _V, "gru.2.bias": _V,
    **{f"gru.{i}.{m}.{p}": _SQ if p == "weight" else _V
       for i in (1, 3) for m in ("gate.0", "res.0", "res.2") for p in ("weight", "bias")},
    "corr.0.weight": (384, 882), "corr.0.bias": _V, "corr.2.weight": _SQ, "corr.2.bias": _V,
    "corr.3.weight": _V, "corr.3.bias": _V, "corr.5.weight": _SQ, "corr.5.bias": _V,
    "d.1.weight": (2, 384), "d.1.bias": (2,), "w.1.weight": (2, 384), "w.1.bias": (2,),
}  # fmt: skip


@pytest.fixture(autouse=True)
def one_thread():
    """One torch thread: the machine is shared, and two contended threads run far slower."""
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


def dpvo_table() -> dict[str, tuple[int, ...]]:
    table = {}
    for enc, out in (("fnet", 128), ("inet", 384)):
        for key, shape in _ENCODER:
            table[f"patchify.{enc}.{key}"] = tuple(out if s == "OUT" else s for s in shape)
    table.update({f"update.{k}": v for k, v in _UPDATE.items()})
    return table


def test_state_dict_matches_dpvo_release_layout():
    state = PatchNet(PatchNetConfig()).state_dict()
    table = dpvo_table()
    assert set(state) == set(table)
    assert {k: tuple(v.shape) for k, v in state.items()} == table
    assert len(table) == 94


def test_dpvo_release_format_loads(tmp_path: Path):
    torch.manual_seed(0)
    src = PatchNet(PatchNetConfig())
    release = OrderedDict((f"module.{k}", v.clone()) for k, v in src.state_dict().items())
    release["module.update.lmbda"] = torch.tensor([1e-3])  # DPVO skips this key on loading
    path = tmp_path / "dpvo.pth"
    torch.save(release, path)
    net, meta = load_checkpoint(path)
    assert meta["source"] == "dpvo" and net.cfg == PatchNetConfig()
    for k, v in src.state_dict().items():
        assert torch.equal(net.state_dict()[k], v)
    flow = make_flow({"kind": "dpvo", "weights": str(path)})
    assert isinstance(flow, LearnedFlow)


def test_checkpoint_errors_name_the_file(tmp_path: Path):
    missing = tmp_path / "nope.pth"
    with pytest.raises(MgslamError, match="nope.pth"):
        load_checkpoint(missing)
    junk = tmp_path / "junk.pth"
    junk.write_bytes(b"not a checkpoint")
    with pytest.raises(MgslamError, match="junk.pth: cannot read"):
        load_checkpoint(junk)
    wrong = tmp_path / "wrong.pth"
    state = PatchNet(PatchNetConfig()).state_dict()
    state["update.d.1.weight"] = torch.zeros(3, 384)
    torch.save(state, wrong)
    with pytest.raises(MgslamError, match="update.d.1.weight"):
        load_checkpoint(wrong)


def test_learned_flow_without_checkpoint_fails_with_hint(monkeypatch, tmp_path: Path):
    import mgslam.frontend.patchnet as patchnet

    monkeypatch.setattr(patchnet, "DEFAULT_WEIGHTS", tmp_path / "absent.pt")
    with pytest.raises(MgslamError, match="tools/train_patchnet.py") as err:
        make_flow({"kind": "learned", "weights": "", "head": "patchnet"})
    assert "\n" not in str(err.value)
    with pytest.raises(MgslamError, match="--weights"):
        make_flow({"kind": "dpvo", "weights": ""})


def test_small_checkpoint_round_trip(tmp_path: Path):
    net = PatchNet(PatchNetConfig.small())
    path = tmp_path / "small.pt"
    save_checkpoint(path, net, {"iterations": 3})
    flow = make_flow({"kind": "learned", "weights": str(path)})
    assert isinstance(flow, LearnedFlow) and flow.iterations == 3
    with pytest.raises(MgslamError, match="not DPVO's"):
        make_flow({"kind": "dpvo", "weights": str(path)})


def test_correlation_equals_sampled_dot_product():
    torch.manual_seed(1)
    fmaps = torch.randn(2, 8, 12, 15)
    centres = torch.tensor([[3.3, 4.7], [0.2, 0.1], [14.6, 11.2], [-2.5, 6.0], [7.0, 5.0]])
    coords = patch_grid(centres, 3)
    patches = torch.randn(5, 8, 3, 3)
    frames = torch.tensor([0, 1, 1, 0, 1])
    got = correlate(patches, fmaps, frames, coords, radius=2)  # (E, dx, dy, P, P)
    r = torch.arange(-2, 3, dtype=torch.float32)
    for e in range(5):
        for a, dx in enumerate(r):
            for b, dy in enumerate(r):
                pts = coords[e].permute(1, 2, 0) + torch.stack([dx, dy])
                ref = (sample(fmaps[frames[e]], pts) * patches[e]).sum(0)
                torch.testing.assert_close(got[e, a, b], ref, atol=1e-4, rtol=1e-4)


def test_soft_aggregation_and_neighbours_match_loops():
    torch.manual_seed(2)
    agg = blocks.SoftAgg(6)
    x = torch.randn(7, 6)
    ids = torch.tensor([5, 2, 5, 9, 2, 5, 9])
    got = agg(x, ids)
    for i in range(7):
        members = (ids == ids[i]).nonzero().reshape(-1)
        w = torch.softmax(agg.g(x[members]), dim=0)
        ref = agg.h((agg.f(x[members]) * w).sum(0))
        torch.testing.assert_close(got[i], ref, atol=1e-5, rtol=1e-5)
    kk = torch.tensor([0, 1, 0, 0, 1, 2])
    jj = torch.tensor([3, 1, 1, 2, 4, 0])
    prev, nxt = blocks.temporal_neighbours(kk, jj)
    assert prev.tolist() == [3, -1, -1, 2, 1, -1]
    assert nxt.tolist() == [-1, 4, 3, 0, -1, -1]


def test_dpvo_forward_at_frontend_shapes():
    """Random DPVO-sized weights, 640x480 grey frames, 96 patches of one host into one target."""
    torch.manual_seed(0)
    flow = LearnedFlow(PatchNet(PatchNetConfig()), iterations=1)
    rng = np.random.default_rng(0)
    images = {4: rng.integers(0, 256, (480, 640), dtype=np.uint8), 7: None}
    images[7] = np.roll(images[4], 3, axis=1)
    centres = rng.uniform(8, [631, 471], (96, 2))
    result = flow.predict(images, np.full(96, 4), np.full(96, 7), centres, centres + [3.0, 0.0])
    assert result.targets.shape == (96, 2) and result.confidence.shape == (96,)
    assert np.all(np.isfinite(result.targets))
    assert np.all((result.confidence >= 0) & (result.confidence <= 1))
    assert set(flow._hidden) and all(k[:2] == (4, 7) for k in flow._hidden)


def test_adapter_caches_and_evicts_by_frame_id():
    torch.manual_seed(0)
    flow = LearnedFlow(PatchNet(PatchNetConfig.small()), iterations=2)
    rng = np.random.default_rng(1)
    imgs = {i: rng.integers(0, 256, (96, 128), dtype=np.uint8) for i in range(3)}
    c = rng.uniform(8, [119, 87], (10, 2))
    first = flow.predict({0: imgs[0], 1: imgs[1]}, np.zeros(10), np.ones(10), c, c)
    again = flow.predict({0: imgs[0], 1: imgs[1]}, np.zeros(10), np.ones(10), c, c)
    assert not np.allclose(first.targets, again.targets)  # the hidden state carried over
    flow.predict({1: imgs[1], 2: imgs[2]}, np.ones(10), np.full(10, 2), c, c)
    assert set(flow._frames) == {1, 2}
    assert all(k[0] != 0 for k in flow._patches) and all(0 not in k[:2] for k in flow._hidden)
    empty = flow.predict(imgs, np.zeros(0), np.zeros(0), np.zeros((0, 2)), np.zeros((0, 2)))
    assert empty.targets.shape == (0, 2)


def test_ground_truth_flow_of_a_translating_camera():
    from mgslam.camera import Intrinsics
    from mgslam.frontend.patchnet.training import gt_flow

    k = Intrinsics(fx=100.0, fy=100.0, cx=39.5, cy=29.5, width=80, height=60)
    depth = np.full((60, 80), 2.0, np.float32)
    target = np.eye(4)
    target[0, 3] = 0.1  # camera moved 10 cm to the right: the scene moves 5 px left
    pts = np.array([[40.0, 30.0], [10.0, 5.0], [2.0, 30.0]])
    uv, ok = gt_flow(depth, np.eye(4), target, depth, k, pts)
    np.testing.assert_allclose(uv, pts - [5.0, 0.0], atol=1e-9)
    assert ok.tolist() == [True, True, False]  # the last one leaves the image
    near = depth.copy()
    near[:, :] = 1.0  # something in front of every point in the target: occluded
    assert not gt_flow(depth, np.eye(4), target, near, k, pts)[1].any()


@pytest.mark.slow
def test_train_tool_trains_resumes_and_evaluates(tmp_path: Path):
    import importlib.util

    spec = importlib.util.spec_from_file_location(
        "train_patchnet", Path(__file__).resolve().parents[1] / "tools" / "train_patchnet.py"
    )
    tool = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(tool)
    common = [
        "--out", str(tmp_path), "--size", "64x48", "--crop", "48x40", "--anchors", "2",
        "--train-seeds", "1", "--heldout-seeds", "2", "--patches", "8", "--batch", "1",
        "--quiet",
    ]  # fmt: skip
    assert tool.main([*common, "--steps", "3"]) == 0
    state = torch.load(tmp_path / "last.pt", weights_only=True)
    assert state["progress"]["step"] == 3 and "optimizer" in state
    assert tool.main([*common, "--steps", "5"]) == 0  # resumes from step 3
    state = torch.load(tmp_path / "last.pt", weights_only=True)
    assert [h["step"] for h in state["progress"]["history"]] == [1, 2, 3, 4, 5]
    assert (tmp_path / "loss.png").stat().st_size > 0
    net, meta = load_checkpoint(tmp_path / "patchnet.pt")
    assert meta["iterations"] == 2 and "heldout_epe" in meta
    assert tool.main([*common, "--train-seeds", "2"]) == 2  # overlaps the held-out seed
