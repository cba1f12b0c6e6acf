"""A map's outputs in the run folder: ``map.ply``, the refined keyframe poses, the exposures."""

from __future__ import annotations

import json
import time
from pathlib import Path
from typing import Any

import numpy as np

from mgslam.atomic import write_json
from mgslam.errors import MgslamError
from mgslam.mapping.mapper import Mapper
from mgslam.trajectory import Trajectory, read_tum, write_tum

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


def read_refined_keyframes(root: Path, keyframes: int) -> np.ndarray | None:
    """The map-refined keyframe poses (keyframes, 4, 4) of a run folder, or None where it has
    none for its ``keyframes`` keyframes."""
    path = root / REFINED_KEYFRAMES_NAME
    if not path.is_file():
        return None
    refined = read_tum(path)
    return refined.poses if len(refined) == keyframes else None


def read_exposures(root: Path, keyframes: int) -> tuple[np.ndarray, np.ndarray] | None:
    """Per-keyframe gains and biases (each (keyframes, 3)) of a run folder, or None where it has
    none for its ``keyframes`` keyframes; MgslamError where the file is unreadable."""
    path = root / EXPOSURE_NAME
    if not path.is_file():
        return None
    try:
        records = json.loads(path.read_text())["keyframes"]
        if len(records) != keyframes:
            return None
        gains = np.array([r["gain"] for r in records], dtype=np.float64).reshape(-1, 3)
        biases = np.array([r["bias"] for r in records], dtype=np.float64).reshape(-1, 3)
    except (OSError, ValueError, KeyError, TypeError) as exc:
        raise MgslamError(f"unreadable exposures: {exc}", path) from None
    return gains, biases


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
