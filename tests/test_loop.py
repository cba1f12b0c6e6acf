"""Loop closure: descriptors, keyframe index, text queries, verification, loop batches."""

from __future__ import annotations

import json
import socket

import cv2
import numpy as np
import pytest

from mgslam.cli.main import main as cli_main
from mgslam.config import load_config
from mgslam.data.synthetic import build_scene, camera_path, render_view, synthetic_intrinsics
from mgslam.errors import MgslamError
from mgslam.factors.batches import BatchKind
from mgslam.frontend.flow import to_grey
from mgslam.frontend.patch_graph import PatchGraph
from mgslam.frontend.remeasure import Remeasured
from mgslam.frontend.tracker import Keyframe
from mgslam.loop.closer import LoopCloser
from mgslam.loop.detection import LoopVerifier, find_candidates
from mgslam.loop.embedding import (
    FALLBACK_DESCRIPTOR,
    ClipEmbedder,
    GradientDescriptor,
    load_clip,
    make_embedder,
)
from mgslam.loop.index import INDEX_NAME, KeyframeIndex
from mgslam.loop.query import query
from mgslam.pipeline import make_sampler

TINY_MODEL = "mgslam-test-tiny"
TINY_CONFIG = {
    "embed_dim": 32,
    "vision_cfg": {"image_size": 32, "layers": 1, "width": 32, "head_width": 16, "patch_size": 8},
    "text_cfg": {"context_length": 16, "vocab_size": 49408, "width": 32, "heads": 2, "layers": 1},
}
W, H = 320, 240


@pytest.fixture(scope="module")
def intrinsics():
    return synthetic_intrinsics(W, H)


@pytest.fixture(scope="module")
def scene():
    return build_scene(0)


@pytest.fixture(scope="module")
def lap():
    """Poses of one lap of the built-in loop, 120 per lap."""
    return camera_path("loop", 120, 15.0, 0).poses


@pytest.fixture(scope="module")
def views(scene, lap, intrinsics) -> dict[int, np.ndarray]:
    """Rendered views at a few lap positions (RGB)."""
    return {i: render_view(scene, lap[i], intrinsics)[0] for i in (0, 1, 2, 3, 30, 60, 90)}


@pytest.fixture(scope="module")
def tiny_clip(tmp_path_factory: pytest.TempPathFactory) -> ClipEmbedder:
    """A small random-initialized open_clip model saved as a local checkpoint and loaded back."""
    import open_clip
    import torch

    folder = tmp_path_factory.mktemp("clip")
    (folder / f"{TINY_MODEL}.json").write_text(json.dumps(TINY_CONFIG))
    open_clip.add_model_config(folder / f"{TINY_MODEL}.json")
    torch.manual_seed(0)
    model = open_clip.create_model(TINY_MODEL, pretrained=None)
    checkpoint = folder / "tiny.pt"
    torch.save(model.state_dict(), checkpoint)
    return load_clip(TINY_MODEL, str(checkpoint), device="cpu")


class FakeBackend:
    def __init__(self) -> None:
        self.values: dict[int, np.ndarray] = {}

    def pose(self, i: int) -> np.ndarray:
        return self.values[i]

    def poses(self, ids) -> np.ndarray:
        return np.stack([self.values[i] for i in ids])


class FakeTracker:
    """The parts of the tracker the loop closer uses; loop batches are recorded."""

    def __init__(self) -> None:
        self.graph = PatchGraph()
        self.backend = FakeBackend()
        self.batches: list[tuple[int, int, np.ndarray, np.ndarray, np.ndarray]] = []
        self.optimized = 0
        self.segment_starts = [0]

        self.joins: list[tuple[int, int]] = []
        self.removed: list[str] = []
        self.remeasured: list[list[str]] = []  # the loop batches of each re-measurement

    def map_of(self, frame: int) -> int:
        segment = sum(start <= frame for start in self.segment_starts) - 1
        return 0 if any(segment in join for join in self.joins) else segment

    def join_maps(self, frame_a: int, frame_b: int) -> None:
        self.joins.append((self.map_of(frame_a), self.map_of(frame_b)))

    def add_loop_edges(self, host, target, patch_ids, flow_targets, confidences) -> str:
        self.batches.append((host, target, patch_ids, flow_targets, confidences))
        return f"l{host}-{target}"

    def remove_loop_edges(self, name: str) -> None:
        self.removed.append(name)

    def optimize_global(self, iterations: int = 3) -> None:
        self.optimized += 1

    def remeasure_graph(self, images, always=(), budget=0, threshold=0.0) -> Remeasured:
        self.remeasured.append(sorted(always))
        return Remeasured(self.remeasured[-1])


def _loop_config(**changes):
    cfg = dict(load_config("default")["loop"])
    cfg.update({"descriptor": "gradient", **changes})
    return cfg


def _feed(closer: LoopCloser, tracker: FakeTracker, images, poses, paths=None) -> None:
    sampler = make_sampler("random", 8, 0)
    for n, (image, pose) in enumerate(zip(images, poses, strict=True)):
        ids = tracker.graph.add_patches(n, sampler.sample(image, 96), np.zeros((96, 3), np.uint8))
        tracker.graph.frames.append(n)
        tracker.backend.values[n] = pose
        path = paths[n] if paths else None
        closer.on_keyframe(tracker, Keyframe(n, 0.5 * n, image, ids, path))


def test_gradient_descriptor(views) -> None:
    d = GradientDescriptor()
    emb = d.embed_images([views[0], views[1], views[60]])
    assert emb.shape == (3, 128)
    assert np.allclose(np.linalg.norm(emb, axis=1), 1.0, atol=1e-5)
    assert emb[0] @ d.embed_one(views[0]) == pytest.approx(1.0, abs=1e-5)
    assert emb[0] @ emb[1] > 0.85  # the next pose along the lap
    assert emb[0] @ emb[2] < 0.6  # the other side of the room


def test_find_candidates_skips_recent_rows() -> None:
    emb = np.eye(6)[[0, 1, 2, 0, 3, 0]].astype(np.float32)
    # query equals rows 0, 3 and 5; with r_recent 2 only rows 0..3 are searched
    assert find_candidates(emb, np.eye(6)[0], 2, 0.5) == [(0, 1.0), (3, 1.0)]
    assert find_candidates(emb, np.eye(6)[0], 6, 0.5) == []
    assert find_candidates(emb, np.eye(6)[1], 0, 1.5) == []


def test_clip_embeddings_stored_and_reloaded(tmp_path, tiny_clip, views, lap) -> None:
    order = [0, 30, 60, 90, 1, 2]
    images = [views[i] for i in order]
    tracker = FakeTracker()
    closer = LoopCloser(_loop_config(batch_size=4), synthetic_intrinsics(W, H), tiny_clip)
    _feed(closer, tracker, images, lap[order], [f"rgb/{i}.png" for i in order])
    closer.finish(tracker)
    closer.write_index(tmp_path / INDEX_NAME, tracker)
    index = KeyframeIndex.read(tmp_path / INDEX_NAME)
    assert index.descriptor == f"clip:{TINY_MODEL}:{tiny_clip.pretrained}"
    assert index.clip_model == (TINY_MODEL, tiny_clip.pretrained)
    assert list(index.frames) == list(range(6))
    assert np.allclose(index.timestamps, 0.5 * np.arange(6))
    assert np.allclose(index.poses, lap[order])
    assert index.paths == [f"rgb/{i}.png" for i in order]
    direct = tiny_clip.embed_images(images)
    assert np.allclose(index.embeddings, direct, atol=1e-5)
    assert np.allclose(np.linalg.norm(index.embeddings, axis=1), 1.0, atol=1e-5)
    assert index.thumbnails.shape == (6, 60, 80, 3)


def test_query_ranking_equals_cosine_ranking(tmp_path, tiny_clip, views, lap, capsys) -> None:
    import torch

    order = [0, 30, 60, 90, 1]
    tracker = FakeTracker()
    closer = LoopCloser(_loop_config(), synthetic_intrinsics(W, H), tiny_clip)
    _feed(closer, tracker, [views[i] for i in order], lap[order])
    closer.finish(tracker)
    run = tmp_path / "run"
    closer.write_index(run / INDEX_NAME, tracker)
    index = KeyframeIndex.read(run / INDEX_NAME)
    text = "a red chair"
    with torch.no_grad():
        t = tiny_clip.model.encode_text(tiny_clip.tokenizer([text])).numpy()[0]
        v = tiny_clip.model.encode_image(
            torch.stack([tiny_clip.preprocess(_pil(views[i])) for i in order])
        ).numpy()
    cosine = (v / np.linalg.norm(v, axis=1, keepdims=True)) @ (t / np.linalg.norm(t))
    expected = list(np.argsort(-cosine, kind="stable"))
    hits = query(index, tiny_clip, text, 5)
    assert [h.row for h in hits] == expected
    assert np.allclose([h.score for h in hits], cosine[expected], atol=1e-4)
    sheet = tmp_path / "sheet.png"
    capsys.readouterr()
    assert cli_main(["query", str(run), text, "--top", "3", "--sheet", str(sheet)]) == 0
    lines = capsys.readouterr().out.splitlines()
    printed = [float(line.split()[2]) for line in lines[1:4]]
    assert printed == pytest.approx([0.5 * expected[k] for k in range(3)])
    png = cv2.imread(str(sheet))
    assert png is not None and png.shape[1] == 3 * 240


def _pil(image: np.ndarray):
    from PIL import Image

    return Image.fromarray(image)


def test_fallback_is_fast_and_says_so(tmp_path, monkeypatch, views, lap, capsys) -> None:
    from huggingface_hub import constants

    monkeypatch.setattr(constants, "HF_HUB_OFFLINE", True)
    attempts: list[object] = []

    def no_network(sock: socket.socket, address: object) -> None:
        attempts.append(address)
        raise OSError("this test allows no network connection")

    # fast means it never waits on the network: no connection is even tried
    monkeypatch.setattr(socket.socket, "connect", no_network)
    messages: list[str] = []
    embedder = make_embedder(
        _loop_config(descriptor="clip"), messages.append, cache_dir=str(tmp_path)
    )
    assert attempts == []
    assert isinstance(embedder, GradientDescriptor)
    assert len(messages) == 1 and "\n" not in messages[0]
    assert "not cached" in messages[0] and FALLBACK_DESCRIPTOR in messages[0]
    # a run with the fallback stores it, and text queries are refused with exit status 2
    tracker = FakeTracker()
    closer = LoopCloser(_loop_config(), synthetic_intrinsics(W, H), embedder)
    _feed(closer, tracker, [views[0], views[60]], lap[[0, 60]])
    closer.finish(tracker)
    closer.write_index(tmp_path / INDEX_NAME, tracker)
    assert KeyframeIndex.read(tmp_path / INDEX_NAME).descriptor == FALLBACK_DESCRIPTOR
    capsys.readouterr()
    assert cli_main(["query", str(tmp_path), "a red chair"]) == 2
    err = capsys.readouterr().err
    assert "text queries need CLIP weights" in err and len(err.strip().splitlines()) == 1


def test_bad_clip_settings_are_user_errors(tmp_path) -> None:
    with pytest.raises(MgslamError, match="unknown CLIP model"):
        load_clip("no-such-model", "laion2b_s34b_b79k")
    with pytest.raises(MgslamError, match="unknown pretrained tag"):
        load_clip("ViT-B-32", "no_such_tag")
    missing = tmp_path / "weights.pt"
    with pytest.raises(MgslamError, match="no such CLIP checkpoint") as info:
        load_clip("ViT-B-32", str(missing))
    assert str(missing) in str(info.value)
    with pytest.raises(MgslamError, match="no keyframe index"):
        KeyframeIndex.read(tmp_path / INDEX_NAME)
    (tmp_path / INDEX_NAME).write_text("not an npz")
    with pytest.raises(MgslamError, match="not a keyframe index"):
        KeyframeIndex.read(tmp_path / INDEX_NAME)


def test_verification_accepts_revisit_and_rejects_unrelated(views, intrinsics) -> None:
    verifier = LoopVerifier(intrinsics, tau_flow=80.0, min_inliers=30)
    centres = make_sampler("random", 8, 0).sample(views[0], 96)
    grey = {i: to_grey(v) for i, v in views.items()}
    near = verifier.verify(grey[0], grey[1], centres)  # 11 cm along the lap
    assert near.accepted, (near.stage, near.detail)
    assert near.inliers >= 30 and near.essential is not None
    assert np.count_nonzero(near.confidences) == near.inliers
    for other in (30, 60):
        wrong = verifier.verify(grey[0], grey[other], centres)
        assert not wrong.accepted
        assert wrong.stage in ("alignment", "flow", "geometry")
        assert np.count_nonzero(wrong.confidences) < 30


def test_closer_adds_both_directions_for_a_revisit(views, lap, intrinsics) -> None:
    # keyframes: 0, far away ones, then the start again (1, 2): r_recent 2
    order = [0, 30, 60, 90, 1, 2]
    tracker = FakeTracker()
    closer = LoopCloser(
        _loop_config(r_recent=2, cooldown=0, tau_sim_fallback=0.6), intrinsics, GradientDescriptor()
    )
    _feed(closer, tracker, [views[i] for i in order], lap[order])
    closer.finish(tracker)
    assert tracker.optimized == 2 * len(closer.loops) >= 2  # before and after re-measuring
    first = closer.loops[0]
    assert first["frames"] == [4, 0]
    assert first["inliers"] >= 30 and first["similarity"] > 0.6
    hosts = [(h, t) for h, t, *_ in tracker.batches[:2]]
    assert hosts == [(4, 0), (0, 4)]
    for host, _, ids, targets, conf in tracker.batches[:2]:
        assert np.all(tracker.graph.host[ids] == host)
        assert targets.shape == (len(ids), 2) and np.count_nonzero(conf) >= 10
    stats = closer.stats()
    assert stats["verified"] == len(closer.loops) and stats["descriptor"] == FALLBACK_DESCRIPTOR


def test_closer_joins_segments_with_a_loop_in_both_directions(views, lap, intrinsics) -> None:
    """Tracking was lost before keyframe 4: the revisit of keyframe 0 joins the two segments;
    a loop with one direction only cannot place one map onto the other and is taken back."""
    order = [0, 30, 60, 90, 1, 2]
    tracker = FakeTracker()
    tracker.segment_starts = [0, 4]
    closer = LoopCloser(
        _loop_config(r_recent=2, cooldown=0, tau_sim_fallback=0.6), intrinsics, GradientDescriptor()
    )
    _feed(closer, tracker, [views[i] for i in order], lap[order])
    closer.finish(tracker)
    assert tracker.joins == [(1, 0)] and closer.stats()["joins"] == 1
    assert closer.loops and closer.loops[0]["frames"] == [4, 0] and tracker.removed == []

    tracker = FakeTracker()
    tracker.segment_starts = [0, 4]
    original = tracker.add_loop_edges

    def forward_only(host, target, *edges):
        if host < target:
            raise ValueError("too few confident edges")
        return original(host, target, *edges)

    tracker.add_loop_edges = forward_only
    closer = LoopCloser(
        _loop_config(r_recent=2, cooldown=0, tau_sim_fallback=0.6), intrinsics, GradientDescriptor()
    )
    _feed(closer, tracker, [views[i] for i in order], lap[order])
    closer.finish(tracker)
    assert tracker.joins == [] and closer.loops == [] and tracker.optimized == 0
    assert tracker.removed == ["l4-0"] and closer.stats()["rejected_segments"] >= 1


def test_loop_batch_moves_isam2_estimate_towards_truth(scene, intrinsics) -> None:
    """On a short tracked graph, true loop edges between the last and first keyframe reduce
    their error against the ground truth."""
    from mgslam.backend import make_backend
    from mgslam.data.frame import Frame
    from mgslam.frontend.flow import make_flow
    from mgslam.frontend.projection import reproject
    from mgslam.frontend.tracker import Tracker
    from mgslam.geometry import invert_pose

    config = load_config("synthetic")
    path = camera_path("loop", 400, 15.0, 0).poses[:18]
    renders = [render_view(scene, pose, intrinsics) for pose in path]
    front, back = config["frontend"], config["backend"]
    tracker = Tracker(
        config.typed().frontend,
        intrinsics,
        make_backend("isam2", back),
        make_flow(config["flow"]),
        make_sampler("random", front["border"], 0),
        huber=back["huber"],
        depth_prior_rel=back["depth_prior_sigma"],
        pose_prior_sigma=back["pose_prior_sigma"],
        scale_prior_sigma=back["scale_prior_sigma"],
    )
    for i, (rgb, _) in enumerate(renders):
        tracker.process(Frame(i, i / 15.0, rgb, intrinsics, path[i]))
    tracker.finish()
    a, b = tracker.keyframes[0], tracker.keyframes[-1]
    K = intrinsics.K

    def true_targets(host: int, target: int) -> tuple[np.ndarray, np.ndarray]:
        ids = tracker.graph.patches_of(host)
        uv = tracker.graph.centre[ids]
        z = renders[host][1][np.round(uv[:, 1]).astype(int), np.round(uv[:, 0]).astype(int)]
        cam = np.c_[(uv - K[[0, 1], 2]) / K[[0, 1], [0, 1]], np.ones(len(uv))] * z[:, None]
        rel = invert_pose(path[target]) @ path[host]
        p = cam @ rel[:3, :3].T + rel[:3, 3]
        return ids, (p[:, :2] / p[:, 2:]) * K[[0, 1], [0, 1]] + K[[0, 1], 2]

    edges = [(b, a, *true_targets(b, a)), (a, b, *true_targets(a, b))]

    def errors() -> tuple[float, float]:
        pose_a, pose_b = tracker.backend.pose(a), tracker.backend.pose(b)
        residual = []
        for host, target, ids, targets in edges:
            hp = tracker.backend.poses([host] * len(ids))
            tp = tracker.backend.poses([target] * len(ids))
            pix, _ = reproject(
                hp, tp, tracker.graph.centre[ids], tracker.backend.depths(ids), intrinsics.vector
            )
            residual.append(np.linalg.norm(pix - targets, axis=1))
        est = invert_pose(pose_a) @ pose_b
        gt = invert_pose(path[a]) @ path[b]
        cos = (np.trace(est[:3, :3].T @ gt[:3, :3]) - 1) / 2
        return float(np.median(np.concatenate(residual))), float(np.degrees(np.arccos(min(cos, 1))))

    before_pose = tracker.backend.pose(b)
    residual_before, rotation_before = errors()
    for host, target, ids, targets in edges:
        tracker.add_loop_edges(host, target, ids, targets, np.ones(len(ids)))
    tracker.optimize_global(10)
    residual_after, rotation_after = errors()
    loops = [x.name for x in tracker.backend.registry.batches(BatchKind.LOOP)]
    assert sorted(loops) == sorted([f"l{b}-{a}", f"l{a}-{b}"])
    assert not np.allclose(tracker.backend.pose(b), before_pose)
    assert residual_after < 0.7 * residual_before, (residual_before, residual_after)
    assert rotation_after <= rotation_before + 0.05, (rotation_before, rotation_after)
