"""The back-end graph as in the paper: backward edges, re-measurement after a loop, every loop."""

from __future__ import annotations

import numpy as np
import pytest
from test_loop import FakeTracker, _feed, _loop_config

from mgslam.config import load_config
from mgslam.data.synthetic import synthetic_intrinsics
from mgslam.factors.batches import BatchKind
from mgslam.frontend.flow import to_grey
from mgslam.frontend.remeasure import chi_square
from mgslam.frontend.tracker import Tracker
from mgslam.loop.closer import LoopCloser
from mgslam.loop.detection import LoopVerifier
from mgslam.loop.embedding import GradientDescriptor
from mgslam.pipeline import build_pipeline

W, H = 320, 240


def _tracker(**frontend) -> Tracker:
    """A tracker of the synthetic preset, tracking only (``frontend`` keys changed)."""
    layer = {"frontend": frontend, "loop": {"enabled": False}, "mapping": {"enabled": False}}
    config = load_config("synthetic", overrides=[layer])
    return build_pipeline(config, synthetic_intrinsics(W, H)).tracker


@pytest.fixture(scope="module")
def tracked(room):
    """A tracker after every third of the first 60 frames of the built-in loop (320x240, 17
    keyframes), and every frame's grey image (the tests below change the tracker)."""
    frames = room(range(0, 60, 3), W, H)
    tracker = _tracker()
    for frame in frames:
        tracker.process(frame)
    tracker.finish()
    return tracker, {f.index: to_grey(f.image) for f in frames}


def test_a_new_frame_gets_backward_edge_batches(room) -> None:
    tracker = _tracker(backward_frames=2)
    for frame in room(range(14), W, H):
        tracker.process(frame)
    newest = tracker.graph.frames[-1]
    backward = [e for e in tracker.graph.edges.values() if e.host == newest]
    assert len(backward) == 2
    assert all(e.target < newest and e.name in tracker.backend.registry for e in backward)
    assert all(len(e.patches) >= 3 for e in backward)


def test_remeasured_batches_fit_the_corrected_graph_better(tracked) -> None:
    """Loop edges aligned from zero motion (as the loop verification does) between the first
    keyframe and one seen 37 px away, a global optimization, then the loop and frozen batches
    measured anew: their chi-square drops."""
    tracker, greys = tracked
    a, b = tracker.keyframes[0], tracker.keyframes[2]
    verifier = LoopVerifier(synthetic_intrinsics(W, H))
    names = []
    for host, target in ((b, a), (a, b)):
        ids = tracker.graph.patches_of(host)
        targets, conf = verifier.align(greys[host], greys[target], tracker.graph.centre[ids])
        names.append(tracker.add_loop_edges(host, target, ids, targets, conf))
    tracker.optimize_global(3)
    frozen = [b.name for b in tracker.backend.registry.batches(BatchKind.FROZEN)]
    assert frozen
    edge_sets = dict(tracker.graph.edges)
    done = tracker.remeasure_graph(greys, names, budget=100_000, threshold=0.0)
    assert set(names) <= set(done.names) and done.edges > 0
    assert len(done.names) >= 0.8 * len(names + frozen)  # the others were moved too little
    before = sum(chi_square(tracker.edges, edge_sets[n]) for n in done.names)
    tracker.optimize_global(3)
    after = sum(chi_square(tracker.edges, tracker.graph.edges[n]) for n in done.names)
    assert after < before, (before, after)
    assert all(tracker.graph.edges[n] is not edge_sets[n] for n in done.names)


def test_every_verified_candidate_becomes_a_loop(views_for_two_loops, intrinsics) -> None:
    """Keyframe 5 (lap position 2) revisits keyframes 0 and 1 (positions 1 and 3): two loops,
    each in both directions, with one global correction; ``max_loops`` 1 keeps only the best."""
    images, poses = views_for_two_loops
    for max_loops, expected in ((3, [[5, 0], [5, 1]]), (1, None)):
        tracker = FakeTracker()
        config = _loop_config(r_recent=2, cooldown=0, tau_sim_fallback=0.6, max_loops=max_loops)
        closer = LoopCloser(config, intrinsics, GradientDescriptor())
        _feed(closer, tracker, images, poses)
        closer.finish(tracker)
        frames = sorted(loop["frames"] for loop in closer.loops)
        if expected is None:
            assert len(frames) == 1 and frames[0][0] == 5
            continue
        assert frames == expected
        assert sorted((h, t) for h, t, *_ in tracker.batches) == [(0, 5), (1, 5), (5, 0), (5, 1)]
        assert tracker.optimized == 2  # before and after the re-measurement, once for both
        assert tracker.remeasured == [sorted(["l5-0", "l0-5", "l5-1", "l1-5"])]


@pytest.fixture(scope="module")
def intrinsics():
    return synthetic_intrinsics(W, H)


@pytest.fixture(scope="module")
def views_for_two_loops(intrinsics):
    from mgslam.data.synthetic import build_scene, camera_path, render_view

    lap = camera_path("loop", 120, 15.0, 0).poses
    order = [1, 3, 30, 60, 90, 2]
    scene = build_scene(0)
    return [render_view(scene, lap[i], intrinsics)[0] for i in order], lap[order]


def test_remeasure_keeps_a_batch_that_cannot_be_measured(tracked) -> None:
    """A frozen batch whose new flow is nowhere confident stays as it was."""
    tracker, greys = tracked
    name = next(b.name for b in tracker.backend.registry.batches(BatchKind.FROZEN))
    edge_set = tracker.graph.edges[name]
    blank = {**greys, edge_set.target: np.zeros_like(greys[edge_set.target])}
    tracker.remeasure_graph(blank, [name], budget=0)
    assert tracker.graph.edges[name] is edge_set
