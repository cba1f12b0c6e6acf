"""Tests of ISAM2 factor batches (factors/batches.py) against a real gtsam.ISAM2."""

from __future__ import annotations

import gtsam
import numpy as np
import pytest

from mgslam.factors import BatchKind, BatchRegistry, FactorBatch

X = gtsam.symbol_shorthand.X
NOISE = gtsam.noiseModel.Isotropic.Sigma(3, 0.1)


def prior(i: int, x: float, y: float = 0.0) -> gtsam.NonlinearFactor:
    return gtsam.PriorFactorPose2(X(i), gtsam.Pose2(x, y, 0.0), NOISE)


def odo(i: int, j: int, dx: float, dy: float = 0.0) -> gtsam.NonlinearFactor:
    return gtsam.BetweenFactorPose2(X(i), X(j), gtsam.Pose2(dx, dy, 0.0), NOISE)


def new_values(*frames: int) -> gtsam.Values:
    values = gtsam.Values()
    for i in frames:
        values.insert(X(i), gtsam.Pose2(float(i), 0.0, 0.0))
    return values


def make_isam(find_unused_slots: bool = False) -> gtsam.ISAM2:
    params = gtsam.ISAM2Params()
    params.setRelinearizeThreshold(1e-6)
    params.relinearizeSkip = 1
    params.findUnusedFactorSlots = find_unused_slots
    return gtsam.ISAM2(params)


def settle(isam: gtsam.ISAM2, steps: int = 3) -> gtsam.Values:
    for _ in range(steps):
        isam.update()
    return isam.calculateEstimate()


def x_of(estimate: gtsam.Values, i: int) -> float:
    return estimate.atPose2(X(i)).x()


def check_slots(registry: BatchRegistry, isam: gtsam.ISAM2) -> None:
    """Every batch's slots hold exactly its factors; no other factor is left in ISAM2."""
    graph = isam.getFactorsUnsafe()
    owned: set[int] = set()
    for batch in registry.batches():
        assert not registry.is_pending(batch.name)
        assert len(batch.indices) == len(batch.factors)
        for slot, factor in zip(batch.indices, batch.factors, strict=True):
            assert graph.at(slot) is factor
            assert slot not in owned
            owned.add(slot)
    live = {i for i in range(graph.size()) if graph.exists(i)}
    assert live == owned
    assert graph.nrFactors() == registry.num_factors()


def test_add_and_commit_assign_slots_in_order() -> None:
    registry = BatchRegistry()
    isam = make_isam()
    p = registry.add("prior", BatchKind.PRIOR, [prior(0, 0.0)], meta={"why": "gauge"})
    w = registry.add("window/0", BatchKind.WINDOW, [odo(0, 1, 1.0), odo(1, 2, 1.0)])
    assert isinstance(p, FactorBatch) and p.meta == {"why": "gauge"}
    assert registry.has_pending and registry.is_pending("window/0")
    graph, remove = registry.pending()
    assert graph.size() == 3 and remove == []
    assert graph.at(0) is p.factors[0] and graph.at(2) is w.factors[1]
    result = isam.update(graph, new_values(0, 1, 2), remove)
    registry.commit(result.getNewFactorsIndices())
    assert p.indices == [0] and w.indices == [1, 2]
    assert not registry.has_pending
    check_slots(registry, isam)
    assert x_of(settle(isam), 2) == pytest.approx(2.0, abs=1e-9)


def test_replace_moves_the_estimate_and_removes_old_slots() -> None:
    registry = BatchRegistry()
    isam = make_isam()
    registry.add("prior", BatchKind.PRIOR, [prior(0, 0.0)])
    registry.add("window", BatchKind.WINDOW, [odo(0, 1, 1.0), odo(1, 2, 1.0)])
    registry.update(isam, new_values(0, 1, 2))
    old_slots = list(registry["window"].indices)
    registry.replace("window", [odo(0, 1, 1.5), odo(1, 2, 2.5)], meta={"round": 2})
    graph, remove = registry.pending()
    assert graph.size() == 2 and remove == sorted(old_slots)
    registry.update(isam)
    estimate = settle(isam)
    assert x_of(estimate, 1) == pytest.approx(1.5, abs=1e-9)
    assert x_of(estimate, 2) == pytest.approx(4.0, abs=1e-9)
    factors = isam.getFactorsUnsafe()
    for slot in old_slots:
        assert not factors.exists(slot) and factors.at(slot) is None
    assert set(registry["window"].indices).isdisjoint(old_slots)
    assert registry["window"].meta == {"round": 2}
    check_slots(registry, isam)
    # graph() holds the current factors only.
    assert registry.graph().size() == 3
    assert registry.graph().error(estimate) == pytest.approx(0.0, abs=1e-12)


def test_replace_before_update_adds_only_the_latest_factors() -> None:
    registry = BatchRegistry()
    isam = make_isam()
    registry.add("prior", BatchKind.PRIOR, [prior(0, 0.0)])
    registry.add("window", BatchKind.WINDOW, [odo(0, 1, 1.0)], meta={"a": 1})
    latest = [odo(0, 1, 3.0)]
    registry.replace("window", latest)  # meta kept
    assert registry["window"].meta == {"a": 1}
    graph, remove = registry.pending()
    assert graph.size() == 2 and remove == []
    registry.update(isam, new_values(0, 1))
    check_slots(registry, isam)
    assert x_of(settle(isam), 1) == pytest.approx(3.0, abs=1e-9)


def test_freeze_blocks_replacement_and_remove_drops_the_batch() -> None:
    registry = BatchRegistry()
    isam = make_isam()
    registry.add("prior", BatchKind.PRIOR, [prior(0, 0.0)])
    registry.add("window", BatchKind.WINDOW, [odo(0, 1, 1.0)])
    registry.add("loop", BatchKind.LOOP, [prior(1, 2.0)])
    registry.update(isam, new_values(0, 1))
    # Equal weights on x0 = 0, x1 - x0 = 1, x1 = 2: least squares gives x1 = 5/3.
    assert x_of(settle(isam), 1) == pytest.approx(5.0 / 3.0, abs=1e-6)
    frozen = registry.freeze("window")
    assert frozen.kind is BatchKind.FROZEN
    assert [b.name for b in registry.batches(BatchKind.FROZEN)] == ["window"]
    assert registry.batches(BatchKind.WINDOW) == []
    with pytest.raises(ValueError, match="frozen"):
        registry.replace("window", [odo(0, 1, 5.0)])
    assert not registry.has_pending  # the failed replace scheduled nothing
    loop_slots = list(registry["loop"].indices)
    removed = registry.remove("loop")
    assert removed.name == "loop" and "loop" not in registry and len(registry) == 2
    assert registry.pending()[1] == loop_slots
    registry.update(isam)
    assert x_of(settle(isam), 1) == pytest.approx(1.0, abs=1e-6)
    assert not isam.getFactorsUnsafe().exists(loop_slots[0])
    check_slots(registry, isam)
    # Relinearizing swaps a frozen batch's factors for an equivalent set; it stays frozen.
    old_slots = list(registry["window"].indices)
    registry.relinearize("window", [odo(0, 1, 1.0)])
    assert registry.pending()[1] == old_slots
    registry.update(isam)
    assert registry["window"].kind is BatchKind.FROZEN
    assert x_of(settle(isam), 1) == pytest.approx(1.0, abs=1e-6)
    check_slots(registry, isam)


def test_remove_of_a_pending_batch_never_reaches_isam() -> None:
    registry = BatchRegistry()
    isam = make_isam()
    registry.add("prior", BatchKind.PRIOR, [prior(0, 0.0)])
    registry.add("window", BatchKind.WINDOW, [odo(0, 1, 1.0)])
    registry.update(isam, new_values(0, 1))
    registry.add("loop", BatchKind.LOOP, [prior(1, 7.0)])
    registry.remove("loop")
    graph, remove = registry.pending()
    assert graph.size() == 0 and remove == []
    assert not registry.has_pending


@pytest.mark.parametrize("find_unused_slots", [False, True])
def test_slot_bookkeeping_over_many_updates(find_unused_slots: bool) -> None:
    rng = np.random.default_rng(3)
    registry = BatchRegistry()
    isam = make_isam(find_unused_slots)
    registry.add("prior", BatchKind.PRIOR, [prior(0, 0.0)])
    registry.add("win/1", BatchKind.WINDOW, [odo(0, 1, 1.0)])
    added = len(registry.update(isam, new_values(0, 1)).getNewFactorsIndices())
    steps = {1: 1.0}
    for frame in range(2, 9):
        # A new frame's batch (two consistent factors) and re-predictions of the window.
        steps[frame] = float(rng.uniform(0.5, 1.5))
        pair = [odo(frame - 1, frame, steps[frame]), odo(frame - 1, frame, steps[frame])]
        registry.add(f"win/{frame}", BatchKind.WINDOW, pair)
        for j in range(max(1, frame - 3), frame):
            steps[j] = float(rng.uniform(0.5, 1.5))
            registry.replace(f"win/{j}", [odo(j - 1, j, steps[j]), odo(j - 1, j, steps[j])])
        if frame - 4 >= 1:
            registry.freeze(f"win/{frame - 4}")
        if frame == 5:
            registry.add("loop/5", BatchKind.LOOP, [odo(0, 5, 999.0)])
        if frame == 7:
            registry.remove("loop/5")  # the loop turned out wrong
        result = registry.update(isam, new_values(frame))
        added += len(result.getNewFactorsIndices())
        check_slots(registry, isam)
    estimate = settle(isam)
    truth = np.cumsum([steps[i] for i in range(1, 9)])
    for i in range(1, 9):
        assert x_of(estimate, i) == pytest.approx(truth[i - 1], abs=1e-6)
    kinds = {b.name: b.kind for b in registry}
    assert kinds["win/4"] is BatchKind.FROZEN and kinds["win/5"] is BatchKind.WINDOW
    assert "loop/5" not in registry
    size = isam.getFactorsUnsafe().size()
    assert size < added if find_unused_slots else size == added
    assert registry.graph().error(estimate) == pytest.approx(0.0, abs=1e-9)


def test_registry_errors_and_queries() -> None:
    registry = BatchRegistry()
    registry.add("a", "window", [prior(0, 0.0)])
    assert registry["a"].kind is BatchKind.WINDOW
    assert BatchKind.LOOP == "loop" and isinstance(BatchKind.PRIOR, str)
    with pytest.raises(ValueError, match="exists"):
        registry.add("a", BatchKind.LOOP, [])
    with pytest.raises(KeyError, match="no factor batch"):
        registry.replace("b", [])
    with pytest.raises(KeyError):
        registry.freeze("b")
    with pytest.raises(KeyError):
        registry.remove("b")
    with pytest.raises(ValueError):
        registry.add("c", "nonsense", [])
    assert "a" in registry and "b" not in registry and len(registry) == 1
    with pytest.raises(ValueError, match="1 were pending"):
        registry.commit([0, 1])
    registry.commit([4])
    assert registry["a"].indices == [4]
    assert [b.name for b in registry] == ["a"]
    assert registry.num_factors() == 1 and registry.graph().size() == 1
