"""Re-measuring the back-end graph at corrected poses, after a loop closure.

MG-SLAM re-runs its patch network over the whole back-end graph after a loop, in sub-batches
grouped by the frame the patches were sampled from (its divide-and-conquer global optimization),
and optimizes again. Here the flow of an edge batch only changes where its starting point does,
so after a loop correction the batches measured anew are those whose reprojection at the
corrected estimate moved from where their flow started: the loop batches always (their first
measurement started at zero motion), frozen batches past ``threshold`` px, most moved first,
within a budget of edges. Their hosts are measured in groups of ``group`` frames; each batch's
factor is swapped for its new measurement (frozen batches too), edge by edge where the new flow
is confident.
"""

from __future__ import annotations

import time
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field

import numpy as np

from mgslam.factors.batches import BatchKind
from mgslam.frontend.edges import MIN_CONFIDENCE, WindowEdges
from mgslam.frontend.patch_graph import EdgeSet
from mgslam.frontend.projection import reproject


@dataclass
class Remeasured:
    """What one re-measurement did: the batches measured anew, their edges, how long it took."""

    names: list[str] = field(default_factory=list)
    edges: int = 0
    seconds: float = 0.0
    select_seconds: float = 0.0  # of ``seconds``: choosing the batches

    @property
    def batches(self) -> int:
        return len(self.names)


def reprojections(edges: WindowEdges, edge_set: EdgeSet) -> tuple[np.ndarray, np.ndarray]:
    """Pixels (n, 2) of an edge set's patches in its target at the current estimate, and
    which of them lie in front of the target camera."""
    return _reproject_all(edges, [edge_set])


def _reproject_all(edges: WindowEdges, sets: list[EdgeSet]) -> tuple[np.ndarray, np.ndarray]:
    """``reprojections`` of several edge sets at once, their edges concatenated in order."""
    if not sets:
        return np.zeros((0, 2)), np.zeros(0, dtype=bool)
    sizes = [len(e.patches) for e in sets]
    ids = np.concatenate([e.patches for e in sets])
    frames, index = np.unique([(e.host, e.target) for e in sets], return_inverse=True)
    poses = edges.backend.poses(frames.tolist())
    pairs = np.repeat(index.reshape(-1, 2), sizes, axis=0)
    return reproject(
        poses[pairs[:, 0]],
        poses[pairs[:, 1]],
        edges.graph.centre[ids],
        edges.backend.depths(ids),
        edges.projector.calib,
    )


def chi_square(edges: WindowEdges, edge_set: EdgeSet) -> float:
    """Sum of the confidence-weighted squared pixel errors of an edge set at the estimate."""
    pixels, front = reprojections(edges, edge_set)
    error = np.where(front, np.sum((pixels - edge_set.targets) ** 2, axis=1), 0.0)
    return float(np.sum(edge_set.weights * error))


def select(
    edges: WindowEdges,
    images: Mapping[int, np.ndarray],
    always: Iterable[str],
    budget: int,
    threshold: float,
) -> list[tuple[EdgeSet, np.ndarray]]:
    """The edge sets to measure anew with their starting pixels: ``always`` (new loop batches),
    then frozen and older loop batches whose reprojection moved a median of over ``threshold``
    px from their last start, most moved first, until ``budget`` edges."""
    wanted = set(always)
    registry = edges.backend.registry
    kinds = (BatchKind.FROZEN, BatchKind.LOOP)
    sets = [
        e
        for name, e in edges.graph.edges.items()
        if name in registry
        and (name in wanted or registry[name].kind in kinds)
        and e.host in images
        and e.target in images
    ]
    if not sets:
        return []
    edges.backend.prefetch()
    pixels, front = _reproject_all(edges, sets)
    old = np.concatenate([e.guesses for e in sets])
    inside = front & edges.projector.inside(pixels)
    start = np.where(inside[:, None], pixels, old)
    moved = np.linalg.norm(start - old, axis=1)
    chosen, ranked = [], []
    stop = 0
    for edge_set in sets:
        part = slice(stop, stop + len(edge_set.patches))
        stop = part.stop
        if edge_set.name in wanted:
            chosen.append((edge_set, start[part]))
        elif (shift := float(np.median(moved[part]))) > threshold:
            ranked.append((-shift, edge_set.name, edge_set, start[part]))
    used = sum(len(e.patches) for e, _ in chosen)
    for _, _, edge_set, begin in sorted(ranked, key=lambda r: (r[0], r[1])):
        if used + len(edge_set.patches) > budget:
            break
        chosen.append((edge_set, begin))
        used += len(edge_set.patches)
    return chosen


def remeasure(
    edges: WindowEdges,
    images: Mapping[int, np.ndarray],
    always: Iterable[str] = (),
    budget: int = 6000,
    threshold: float = 1.5,
    group: int = 16,
) -> Remeasured:
    """Measure the selected edge sets (see ``select``) anew and swap their batches' factors;
    call the global optimization after it."""
    t = time.perf_counter()
    chosen = select(edges, images, always, budget, threshold)
    hosts = sorted({e.host for e, _ in chosen})
    done = Remeasured(select_seconds=time.perf_counter() - t)
    for first in range(0, len(hosts), group):  # the paper's sub-batches by patch frame
        part = set(hosts[first : first + group])
        batch = [(e, start) for e, start in chosen if e.host in part]
        result = edges.flow.predict(
            images,
            np.concatenate([np.full(len(e.patches), e.host) for e, _ in batch]),
            np.concatenate([np.full(len(e.patches), e.target) for e, _ in batch]),
            edges.graph.centre[np.concatenate([e.patches for e, _ in batch])],
            np.concatenate([start for _, start in batch]),
        )
        offset = 0
        for edge_set, start in batch:
            part_of = slice(offset, offset + len(edge_set.patches))
            offset = part_of.stop
            flow, conf = result.targets[part_of], result.confidence[part_of]
            measured = _replace(edges, edge_set, start, flow, conf)
            if measured:
                done.names.append(edge_set.name)
                done.edges += measured
    done.seconds = time.perf_counter() - t
    return done


def _replace(
    edges: WindowEdges, edge_set: EdgeSet, start: np.ndarray, flow: np.ndarray, conf: np.ndarray
) -> int:
    """Swap an edge set and its batch for the new measurement; an edge whose new flow is not
    confident keeps its old one (a failed alignment must not weaken the graph). Returns the
    number of edges measured anew (none: nothing changes)."""
    new = conf > MIN_CONFIDENCE
    if not new.any():
        return 0
    fresh = EdgeSet(
        edge_set.host,
        edge_set.target,
        edge_set.patches,
        np.where(new[:, None], start, edge_set.guesses),
        np.where(new[:, None], flow, edge_set.targets),
        np.where(new, conf, edge_set.weights),
        edge_set.name,
    )
    edges.graph.put_edges(fresh)
    pair = edges.pair_edges(fresh.patches, fresh.targets, fresh.weights)
    edges.backend.remeasure(edge_set.name, pair)
    return int(new.sum())
