"""The tracker's patch-to-frame edges, one factor batch per (host, target) pair: the window's,
requested as (host, target, patch ids, starting pixels) and measured by the patch flow in one
call, and the loop closer's, measured by its verification."""

from __future__ import annotations

import time
from collections import defaultdict
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field

import numpy as np

from mgslam.backend.solvers import EdgeBatch, GraphBackend
from mgslam.factors.batches import BatchKind
from mgslam.factors.reprojection import PairEdges
from mgslam.frontend.flow_types import FlowResult, PatchFlow
from mgslam.frontend.patch_graph import EdgeSet, PatchGraph, PatchPositions
from mgslam.frontend.projection import PatchProjector
from mgslam.geometry import rotation_angle

MIN_CONFIDENCE = 0.05
MIN_EDGES = 3

EdgeRequest = tuple[int, int, np.ndarray, np.ndarray]  # host, target, patch ids, guesses


@dataclass
class WindowEdges:
    """Places the edge batches; keeps the window batches' names, in order, until they are
    frozen, and in ``newest`` the measured positions of patches in the newest frame.

    ``images`` (grey, by frame) and ``timings`` are the tracker's, read and added to in place.
    """

    graph: PatchGraph
    backend: GraphBackend
    projector: PatchProjector
    flow: PatchFlow
    images: Mapping[int, np.ndarray]
    timings: dict[str, float]
    huber: float
    # > 0: no window edge between frames whose cameras turned more than this many degrees apart
    # (the flow moves each patch rigidly: it cannot follow the patch's perspective change)
    max_rotation: float = 0.0
    names: dict[str, None] = field(default_factory=dict, init=False)  # window batches, in order
    newest: PatchPositions = field(default_factory=PatchPositions, init=False)

    def pair_edges(self, ids: np.ndarray, targets: np.ndarray, weights: np.ndarray) -> PairEdges:
        """The measurements of edges from patches ``ids`` (one host) to their flow targets."""
        return PairEdges(
            self.projector.calib,
            self.backend.slots(ids),
            self.graph.centre[ids],
            targets,
            weights,
            self.huber,
        )

    def add_loop(
        self,
        host: int,
        target: int,
        patch_ids: np.ndarray,
        flow_targets: np.ndarray,
        confidences: np.ndarray,
    ) -> str:
        """Add the loop batch of the confident edges from ``host``'s patches into ``target``;
        returns its name."""
        patch_ids = np.asarray(patch_ids, dtype=np.int64)
        keep = np.asarray(confidences) > MIN_CONFIDENCE
        if keep.sum() < MIN_EDGES:
            raise ValueError(f"a loop batch needs at least {MIN_EDGES} confident edges")
        name = f"l{host}-{target}"
        ids, flow, conf = (
            patch_ids[keep],
            np.asarray(flow_targets)[keep],
            np.asarray(confidences)[keep],
        )
        self.graph.put_edges(EdgeSet(host, target, ids, flow, flow, conf, name=name))
        edges = self.pair_edges(ids, flow, conf)
        self.backend.set_edges(BatchKind.LOOP, target, [(name, host, edges)])
        return name

    def remove_loop(self, name: str) -> None:
        self.backend.remove(name)
        self.graph.drop_edges(name)

    def measure(self, requests: list[EdgeRequest]) -> None:
        """Run the patch flow once on the edges of every request and (re)place their batches."""
        if not requests:
            return
        ids = np.concatenate([r[2] for r in requests])
        result = self.flow.predict(
            self.images,
            np.concatenate([np.full(len(r[2]), r[0]) for r in requests]),
            np.concatenate([np.full(len(r[2]), r[1]) for r in requests]),
            self.graph.centre[ids],
            np.concatenate([r[3] for r in requests]),
        )
        t = time.perf_counter()
        start, placed, newest = 0, defaultdict(list), []
        for host, target, host_ids, guesses in requests:
            part = slice(start, start + len(host_ids))
            start = part.stop
            flow, confidence = result.targets[part], result.confidence[part]
            # per-axis factor weights where the flow has them, else the confidence
            weights = confidence if result.weights is None else result.weights[part]
            keep = confidence > MIN_CONFIDENCE
            if target == self.graph.frames[-1] and host != target:
                newest.append((host_ids[keep], flow[keep]))
            name = f"e{host}-{target}"
            if keep.sum() < MIN_EDGES:
                if name in self.backend.registry:
                    self.backend.remove(name)
                    self.graph.drop_edges(name)
                    self.names.pop(name, None)
                continue
            edges = EdgeSet(
                host, target, host_ids[keep], guesses[keep], flow[keep], confidence[keep]
            )
            self.graph.put_edges(edges)
            self.names[name] = None
            placed[target].append(
                (name, host, self.pair_edges(edges.patches, edges.targets, weights[keep]))
            )
        if newest:  # positions in the newest frame start the next one
            patch_ids, positions = zip(*newest, strict=True)
            self.newest.update(np.concatenate(patch_ids), np.concatenate(positions))
        for target, batches in placed.items():
            self.backend.set_edges(BatchKind.WINDOW, target, batches)
        self.timings["factors"] += time.perf_counter() - t

    def forward_requests(
        self, n: int, hosts: list[int], tracked: np.ndarray, tracks: FlowResult, pose: np.ndarray
    ) -> list[EdgeRequest]:
        """Every live patch of ``hosts`` into new frame ``n`` at ``pose``: from its track where
        the patches ``tracked`` give it one, else from its reprojection."""
        ids = np.concatenate([self.graph.patches_of(h) for h in hosts]).astype(np.int64)
        guesses, valid = self.projector.reproject(ids, self.backend.depths(ids), pose)
        has_track = tracks.confidence > 0
        order = np.argsort(ids)
        rows = order[np.searchsorted(ids, tracked[has_track], sorter=order)]
        guesses[rows] = tracks.targets[has_track]
        keep = valid & self.projector.inside(guesses)
        owner = self.graph.host[ids]
        requests = []
        for h in self._turned_less(hosts, pose):
            sel = keep & (owner == h)
            if sel.sum() >= MIN_EDGES:
                requests.append((h, n, ids[sel], guesses[sel]))
        return requests

    def backward_requests(self, n: int, targets: Iterable[int]) -> list[EdgeRequest]:
        """DPVO's backward edges: the new patches of frame ``n`` into frames ``targets``,
        starting at their reprojection."""
        ids = self.graph.patches_of(n)
        depth = self.backend.depths(ids)
        requests = []
        for target in targets:
            if target not in self.images or not self._turned_less([n], self.backend.pose(target)):
                continue
            guesses, valid = self.projector.reproject(ids, depth, self.backend.pose(target))
            keep = valid & self.projector.inside(guesses)
            if keep.sum() >= MIN_EDGES:
                requests.append((n, target, ids[keep], guesses[keep]))
        return requests

    def _turned_less(self, frames: Iterable[int], pose: np.ndarray) -> list[int]:
        """``frames`` whose camera turned at most ``max_rotation`` degrees from ``pose``'s."""
        frames = list(frames)
        if self.max_rotation <= 0 or not frames:
            return frames
        rel = np.einsum(
            "nji,jk->nik", self.backend.poses(np.asarray(frames))[:, :3, :3], pose[:3, :3]
        )
        within = np.degrees(rotation_angle(rel)) <= self.max_rotation
        return [f for f, ok in zip(frames, within, strict=True) if ok]

    def repredict(self, n: int, threshold: float = 1.5) -> bool:
        """Re-measure the newest frame's edge sets whose reprojection moved; True if any did."""
        requests = []
        pose = self.backend.pose(n)
        for edge_set in [e for e in self.graph.edges.values() if e.target == n]:
            ids = edge_set.patches
            reproj, valid = self.projector.reproject(ids, self.backend.depths(ids), pose)
            moved = np.linalg.norm(reproj - edge_set.guesses, axis=1)
            if np.max(moved) > threshold:
                guesses = np.where(
                    (valid & self.projector.inside(reproj))[:, None], reproj, edge_set.guesses
                )
                requests.append((edge_set.host, n, ids, guesses))
        t = time.perf_counter()
        self.measure(requests)
        self.timings["flow"] += time.perf_counter() - t
        return bool(requests)

    def remove_frame(self, frame: int) -> list[EdgeBatch]:
        """Drop ``frame`` from the graph with the batches of every edge set touching it; returns
        the measurements of those batches."""
        removed = []
        for edge_set in self.graph.remove_frame(frame):
            if edge_set.name in self.backend.edge_batches:
                removed.append(self.backend.edge_batches[edge_set.name])
            self.backend.remove(edge_set.name)
            self.names.pop(edge_set.name, None)
        return removed

    def freeze_outside(self, window: set[int]) -> None:
        """Freeze the batches into frames that left the ``window``."""
        leaving = [n for n in self.names if self.graph.edges[n].target not in window]
        self.backend.freeze(leaving)
        for name in leaving:
            del self.names[name]

    def freeze_all(self) -> None:
        """Freeze every window batch (the segment ends)."""
        self.backend.freeze(self.names)
        self.names.clear()

    def clear_newest(self) -> None:
        """A new frame comes: forget the positions measured in the one before."""
        self.newest = PatchPositions()
