"""A map's outputs in the run folder: ``map.ply``, the refined keyframe poses, the exposures."""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any

from mgslam.atomic import write_json
from mgslam.mapping.mapper import Mapper
from mgslam.trajectory import Trajectory, write_tum

MAP_NAME = "map.ply"
REFINED_KEYFRAMES_NAME = "keyframes_refined.tum"
EXPOSURE_NAME = "exposure.json"


def write_map_outputs(mapper: Mapper, out_dir: Path) -> dict[str, str]:
    """``map.ply``, the map-refined keyframe poses and the keyframes' exposures, each written
    atomically into ``out_dir``; returns what was written, by kind."""
    written: dict[str, str] = {}
    if not len(mapper.map):
        return written
    mapper.save(str(out_dir / MAP_NAME))
    written["map"] = MAP_NAME
    views = sorted(mapper.views, key=lambda v: v.timestamp)
    if mapper.cameras.refine_poses and views:
        refined = mapper.refined_poses()
        stamps = [v.timestamp for v in views]
        trajectory = Trajectory(stamps, [refined[v.frame] for v in views])
        write_tum(out_dir / REFINED_KEYFRAMES_NAME, trajectory)
        written["refined_keyframes"] = REFINED_KEYFRAMES_NAME
    if mapper.cameras.exposure_mode != "none":
        write_json(
            out_dir / EXPOSURE_NAME,
            {
                "mode": mapper.cameras.exposure_mode,
                "model": "render * gain + bias, per keyframe; other frames: nearest keyframe",
                "keyframes": mapper.cameras.records(),
            },
        )
        written["exposure"] = EXPOSURE_NAME
    return written


def finish_map(
    mapper: Mapper, tracker: Any, out_dir: Any, refine: bool = True, progress: bool = False
) -> dict[str, Any]:
    """End of tracking: final poses, final refinement, the map's outputs; returns the mapping
    stats. An interrupt during the refinement keeps the map as it stands.

    Call after ``tracker.finish()`` (and the loop closer's last optimization).
    """
    t = time.perf_counter()
    poses = tracker.keyframe_poses(sorted(set(mapper._submitted) & set(tracker.graph.frames)))
    if not refine:
        mapper.cfg["final_iterations"] = 0
        mapper.cfg["final_seconds"] = 0.0
    mapper.finish(poses if tracker.initialized else None, progress=progress)
    stats = mapper.summary()
    stats["finish_s"] = time.perf_counter() - t
    stats.update(write_map_outputs(mapper, Path(out_dir)))
    return stats
