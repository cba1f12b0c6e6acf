"""Which segment tracked a frame, and which map loops joined it into."""

from __future__ import annotations

from mgslam.frontend.segments import SegmentMaps


def test_frames_belong_to_the_segment_that_started_before_them() -> None:
    maps = SegmentMaps([0, 40, 90], [])
    assert [maps.segment_of(f) for f in (0, 39, 40, 89, 90, 500)] == [0, 0, 1, 1, 2, 2]
    assert [maps.map_of(f) for f in (5, 50, 95)] == [0, 1, 2]


def test_joins_chain_to_the_oldest_map() -> None:
    starts: list[int] = [0, 40, 90]
    joins: list[list[int]] = []
    maps = SegmentMaps(starts, joins)
    # a loop between segments 2 and 1: segment 2's gauge goes, it takes segment 1's map
    assert maps.join(95, 45) == 90
    assert maps.map_of(95) == 1 and maps.map_of(45) == 1 and maps.map_of(5) == 0
    # then one between segment 1's map (through a frame of segment 2) and segment 0
    assert maps.join(5, 100) == 40
    assert {maps.map_of(f) for f in (5, 45, 95)} == {0}
    assert joins == [[90, 40], [40, 0]]  # the tracker's statistics see every join
