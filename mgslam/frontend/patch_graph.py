"""DPVO's bipartite patch-frame graph, with its state in a few arrays.

Frames in the graph are the keyframes so far plus the newest frames still under test; patches
are hosted by a frame at a pixel centre; edges connect a patch to a later frame. Edges are grouped
per (host, target) frame pair: one pair is one factor batch in the backend.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


@dataclass
class EdgeSet:
    """The edges of one (host, target) frame pair and the flow that measured them."""

    host: int
    target: int
    patches: np.ndarray  # (n,) patch ids
    guesses: np.ndarray  # (n, 2) reprojections the flow started from
    targets: np.ndarray  # (n, 2) flow targets
    weights: np.ndarray  # (n,) confidences
    name: str = ""  # its batch name; default e{host}-{target}

    def __post_init__(self) -> None:
        self.name = self.name or f"e{self.host}-{self.target}"


class PatchPositions:
    """Pixel positions of patches in one frame, looked up by patch id (sorted id arrays)."""

    def __init__(self) -> None:
        self.ids = np.zeros(0, dtype=np.int64)
        self.xy = np.zeros((0, 2))

    def update(self, ids: np.ndarray, xy: np.ndarray) -> None:
        """Set the positions of patches ``ids`` (replacing any they had)."""
        ids = np.concatenate([ids, self.ids])  # new first: np.unique keeps first occurrences
        self.ids, first = np.unique(ids, return_index=True)
        self.xy = np.concatenate([xy, self.xy])[first]

    def find(self, ids: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Which of ``ids`` have a position, and the positions (rows of the others are junk)."""
        if len(self.ids) == 0:
            return np.zeros(len(ids), dtype=bool), np.zeros((len(ids), 2))
        rows = np.minimum(np.searchsorted(self.ids, ids), len(self.ids) - 1)
        return self.ids[rows] == ids, self.xy[rows]


def pixel_colours(image: np.ndarray, centres: np.ndarray) -> np.ndarray:
    """RGB colours (n, 3) of an RGB or grey ``image`` at the pixels nearest ``centres``."""
    xy = np.round(centres).astype(int)
    xy[:, 0] = np.clip(xy[:, 0], 0, image.shape[1] - 1)
    xy[:, 1] = np.clip(xy[:, 1], 0, image.shape[0] - 1)
    return (
        image[xy[:, 1], xy[:, 0]]
        if image.ndim == 3
        else np.repeat(image[xy[:, 1], xy[:, 0], None], 3, 1)
    )


@dataclass
class PatchGraph:
    """Frames, patches and edges of the tracker."""

    frames: list[int] = field(default_factory=list)  # graph frame ids, oldest first
    host: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=np.int64))
    centre: np.ndarray = field(default_factory=lambda: np.zeros((0, 2)))
    colour: np.ndarray = field(default_factory=lambda: np.zeros((0, 3), dtype=np.uint8))
    edges: dict[str, EdgeSet] = field(default_factory=dict)  # change with put/drop_edges
    removed: set[int] = field(default_factory=set)
    _ranges: dict[int, tuple[int, int]] = field(default_factory=dict, repr=False)
    _touching: dict[int, set[str]] = field(default_factory=dict, repr=False)

    @property
    def num_patches(self) -> int:
        return len(self.host)

    def add_patches(self, frame: int, centres: np.ndarray, colours: np.ndarray) -> np.ndarray:
        """Append patches hosted by ``frame``; returns their ids."""
        start = self.num_patches
        self.host = np.concatenate([self.host, np.full(len(centres), frame, dtype=np.int64)])
        self.centre = np.concatenate([self.centre, np.asarray(centres, dtype=np.float64)])
        self.colour = np.concatenate([self.colour, np.asarray(colours, dtype=np.uint8)])
        if frame not in self._ranges:  # a frame's patches are added at once
            self._ranges[frame] = (start, self.num_patches)
        return np.arange(start, self.num_patches)

    def patches_of(self, frame: int) -> np.ndarray:
        span = self._ranges.get(frame)  # absent where ``host`` was filled in directly
        return np.arange(*span) if span is not None else np.nonzero(self.host == frame)[0]

    def put_edges(self, edge_set: EdgeSet) -> None:
        """Add or replace the edge set under its name."""
        self.edges[edge_set.name] = edge_set
        for frame in (edge_set.host, edge_set.target):
            self._touching.setdefault(frame, set()).add(edge_set.name)

    def drop_edges(self, name: str) -> EdgeSet | None:
        edge_set = self.edges.pop(name, None)
        if edge_set is not None:
            for frame in (edge_set.host, edge_set.target):
                self._touching.get(frame, set()).discard(name)
        return edge_set

    def edges_touching(self, frame: int) -> list[EdgeSet]:
        names = self._touching.get(frame, set())
        return [self.edges[n] for n in sorted(names) if n in self.edges]  # a stable order

    def remove_frame(self, frame: int) -> list[EdgeSet]:
        """Drop ``frame`` from the graph with every edge set touching it; returns those sets."""
        dropped = self.edges_touching(frame)
        for edge_set in dropped:
            self.drop_edges(edge_set.name)
        self.frames.remove(frame)
        self.removed.add(frame)
        return dropped
