"""Peer baselines (ORB VO, COLMAP incremental mapping) on a tiny rendered sequence."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from mgslam.data.detect import open_sequence
from mgslam.data.synthetic import camera_path, render_sequence
from mgslam.errors import MgslamError
from mgslam.eval.peers import colmap_mapping, orb_vo, peer_ate, select_keyframes
from mgslam.eval.trajectory import write_tum


def render_tiny(folder: Path) -> Path:
    """30 frames at 320x240: the first 6 s of the loop room's lap, rendered at 5 Hz."""
    lap = camera_path("loop", 400, 15.0, 0)
    source = folder / "loop-start.txt"
    write_tum(source, lap.subset(np.arange(90)))
    return render_sequence(folder / "seq", source, 30, 5.0, 0, 320, 240, progress=False)


@pytest.fixture(scope="module")
def tiny(tmp_path_factory: pytest.TempPathFactory):
    reader = open_sequence(render_tiny(tmp_path_factory.mktemp("peers")), width=320, height=240)
    return list(reader), reader.ground_truth()


def test_orb_vo_tracks_the_tiny_sequence(tiny) -> None:
    frames, gt = tiny
    result = orb_vo(frames)
    assert result.name == "orb-vo" and result.frames == len(frames) == 30
    assert result.registered >= 27  # at most the frames before the two-view start are lost
    assert result.seconds > 0 and result.stats["keyframes"] >= 3
    error = peer_ate(gt, result)
    assert error is not None and error < 0.05 * gt.path_length()


def test_orb_vo_without_motion_gives_no_poses(tiny) -> None:
    frames, _ = tiny
    still = [frames[0]] * 5
    result = orb_vo(still)
    assert result.registered == 0 and peer_ate(tiny[1], result) is None


def test_colmap_maps_the_keyframes(tiny, tmp_path: Path) -> None:
    frames, gt = tiny
    chosen = select_keyframes(frames, [f.timestamp for f in frames[::3]])
    assert [f.index for f in chosen] == list(range(0, 30, 3))
    result = colmap_mapping(chosen, work_dir=tmp_path / "colmap", max_features=1024)
    assert result.name == "colmap" and result.frames == 10
    assert result.registered >= 8
    error = peer_ate(gt, result)
    assert error is not None and error < 0.05 * gt.path_length()
    assert (tmp_path / "colmap" / "database.db").is_file()


def test_peers_refuse_no_frames() -> None:
    with pytest.raises(MgslamError):
        orb_vo([])
    with pytest.raises(MgslamError):
        colmap_mapping([])
