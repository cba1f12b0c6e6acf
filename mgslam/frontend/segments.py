"""Segments and the maps that loops join them into.

Tracking starts a new segment (a new two-view start, its own gauge) when relocalization fails
for long; a loop verified between two segments joins their maps. ``SegmentMaps`` answers which
segment tracked a graph frame and which map that segment now belongs to (the oldest segment of
the joined ones).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


@dataclass
class SegmentMaps:
    """``starts``: the first graph frame of each segment; ``joins``: per join the first frames of
    the younger and the older segment (both lists are the tracker's statistics)."""

    starts: list[int]
    joins: list[list[int]]
    _joined: dict[int, int] = field(default_factory=dict)  # segment -> older segment joined to

    def segment_of(self, frame: int) -> int:
        """Which segment (0, 1, ...) tracked graph frame ``frame``."""
        return int(np.searchsorted(self.starts, frame, side="right")) - 1

    def map_of(self, frame: int) -> int:
        """The map of graph frame ``frame``: the oldest of the segments joined to its own."""
        segment = self.segment_of(frame)
        while segment in self._joined:
            segment = self._joined[segment]
        return segment

    def join(self, frame_a: int, frame_b: int) -> int:
        """Join the maps of two frames; returns the first frame of the younger map's segment."""
        a, b = self.map_of(frame_a), self.map_of(frame_b)
        young, old = max(a, b), min(a, b)
        self._joined[young] = old
        self.joins.append([self.starts[young], self.starts[old]])
        return self.starts[young]
