"""Peer baselines on the same frames: OpenCV ORB visual odometry and COLMAP incremental mapping.

Both return a ``PeerResult``: the estimated camera-to-world trajectory (monocular, so in an
arbitrary scale: evaluate with Sim(3) alignment) and the seconds the estimation took (images
already in memory; reading them is not counted).

* ``orb_vo`` (in ``mgslam.bench.orb_vo``): the classical floor. ORB features matched against
  the last keyframe; the first pose pair from the essential matrix (unit baseline), later poses
  by PnP against points triangulated between keyframes, so the chain keeps one (drifting) scale.
* ``colmap_mapping``: SIFT features, sequential matching and incremental mapping through
  pycolmap on a subset of the frames (the keyframes), with the intrinsics fixed.
"""

from __future__ import annotations

import shutil
import tempfile
import time
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from mgslam.camera import Intrinsics
from mgslam.data.frame import Frame
from mgslam.errors import MgslamError
from mgslam.geometry import invert_pose
from mgslam.trajectory import Trajectory

__all__ = ["PeerResult", "colmap_mapping", "peer_ate", "select_keyframes"]


@dataclass
class PeerResult:
    """A peer's estimate: trajectory (camera-to-world), wall seconds, frames given and posed."""

    name: str
    trajectory: Trajectory
    seconds: float
    frames: int
    stats: dict[str, Any] = field(default_factory=dict)

    @property
    def registered(self) -> int:
        """Frames that received a pose."""
        return len(self.trajectory)

    @property
    def fps(self) -> float:
        """Frames given per second of estimation."""
        return self.frames / self.seconds if self.seconds > 0 else 0.0


def peer_ate(gt: Trajectory, result: PeerResult, max_diff: float = 0.02) -> float | None:
    """Sim(3) ATE RMSE (m) of a peer's trajectory, None where it has too few poses to align."""
    from mgslam.eval.metrics import ate

    if len(result.trajectory) < 3:
        return None
    try:
        return float(ate(gt, result.trajectory, "sim3", max_diff).rmse)
    except MgslamError:
        return None


def materialize(frames: Iterable[Frame]) -> list[Frame]:
    """The frames as a list (a peer reads them more than once); none is an error."""
    frames = list(frames)
    if not frames:
        raise MgslamError("no frames for the peer baseline")
    return frames


# ----------------------------------------------------------------------------- COLMAP


def colmap_mapping(
    frames: Iterable[Frame],
    intrinsics: Intrinsics | None = None,
    *,
    work_dir: str | Path | None = None,
    seed: int = 0,
    threads: int = 1,
    max_features: int = 4096,
    overlap: int = 10,
) -> PeerResult:
    """COLMAP incremental mapping (pycolmap) of ``frames`` with fixed pinhole ``intrinsics``.

    Images are written into ``work_dir`` (a temporary folder when None, removed afterwards);
    the timed part is feature extraction, sequential matching (``overlap`` neighbours) and
    mapping. The largest reconstruction gives the poses; unregistered frames have none.
    """
    import pycolmap

    frames = materialize(frames)
    k = intrinsics or frames[0].intrinsics
    pycolmap.logging.minloglevel = 2  # errors only: COLMAP logs every step at INFO
    own = work_dir is None
    root = Path(tempfile.mkdtemp(prefix="mgslam-colmap-")) if own else Path(work_dir)
    try:
        images = root / "images"
        names = _write_images(frames, images)
        database = root / "database.db"
        if database.exists():
            database.unlink()
        sparse = root / "sparse"
        sparse.mkdir(exist_ok=True)
        options = _colmap_options(k, max(int(threads), 1), seed, max_features, overlap)
        started = time.perf_counter()
        pycolmap.extract_features(
            database,
            images,
            image_names=sorted(names),
            camera_mode=pycolmap.CameraMode.SINGLE,
            reader_options=options["reader"],
            extraction_options=options["extraction"],
            device=pycolmap.Device.cpu,
        )
        pycolmap.match_sequential(
            database,
            matching_options=options["matching"],
            pairing_options=options["pairing"],
            device=pycolmap.Device.cpu,
        )
        models = pycolmap.incremental_mapping(database, images, sparse, options["mapping"])
        seconds = time.perf_counter() - started
        traj = _largest_model_trajectory(models, names)
        return PeerResult("colmap", traj, seconds, len(frames), {"models": len(models)})
    finally:
        if own:
            shutil.rmtree(root, ignore_errors=True)


def _write_images(frames: list[Frame], images: Path) -> dict[str, float]:
    """The frames as PNG files in ``images``: file name -> timestamp."""
    images.mkdir(parents=True, exist_ok=True)
    names: dict[str, float] = {}
    for frame in frames:
        name = f"{frame.index:06d}.png"
        image = frame.image[:, :, ::-1] if frame.image.ndim == 3 else frame.image
        if not cv2.imwrite(str(images / name), image):
            raise MgslamError("cannot write image", images / name)
        names[name] = frame.timestamp
    return names


def _colmap_options(
    k: Intrinsics, threads: int, seed: int, max_features: int, overlap: int
) -> dict[str, Any]:
    """pycolmap's reader, extraction, matching, pairing and mapping options (CPU, fixed K)."""
    import pycolmap

    reader = pycolmap.ImageReaderOptions()
    reader.camera_model = "PINHOLE"
    reader.camera_params = f"{k.fx},{k.fy},{k.cx},{k.cy}"
    extraction = pycolmap.FeatureExtractionOptions()
    extraction.use_gpu = False
    extraction.num_threads = threads
    extraction.sift.max_num_features = int(max_features)
    matching = pycolmap.FeatureMatchingOptions()
    matching.use_gpu = False
    matching.num_threads = threads
    pairing = pycolmap.SequentialPairingOptions()
    pairing.overlap = int(overlap)
    pairing.loop_detection = False
    pairing.num_threads = threads
    mapping = pycolmap.IncrementalPipelineOptions()
    mapping.num_threads = threads
    mapping.random_seed = int(seed)
    mapping.ba_refine_focal_length = False
    mapping.ba_refine_principal_point = False
    mapping.ba_refine_extra_params = False
    mapping.min_model_size = 3
    return {
        "reader": reader,
        "extraction": extraction,
        "matching": matching,
        "pairing": pairing,
        "mapping": mapping,
    }


def _largest_model_trajectory(models: dict[Any, Any], names: dict[str, float]) -> Trajectory:
    """Camera-to-world poses of the registered images of the largest model, in time order."""
    poses: dict[str, np.ndarray] = {}
    if models:
        best = max(models.values(), key=lambda m: m.num_reg_images())
        for image in best.images.values():
            if image.has_pose:
                t_cw = np.eye(4)
                t_cw[:3] = image.cam_from_world().matrix()
                poses[image.name] = invert_pose(t_cw)
    order = sorted(poses, key=lambda n: names[n])
    return Trajectory(
        np.array([names[n] for n in order]),
        np.array([poses[n] for n in order]).reshape(-1, 4, 4),
    )


def select_keyframes(frames: Sequence[Frame], timestamps: Iterable[float]) -> list[Frame]:
    """The frames whose timestamps are nearest (within 1 ms) to ``timestamps``."""
    stamps = np.array([f.timestamp for f in frames])
    chosen: list[Frame] = []
    for t in timestamps:
        i = int(np.argmin(np.abs(stamps - t)))
        if abs(stamps[i] - t) < 1e-3 and (not chosen or chosen[-1] is not frames[i]):
            chosen.append(frames[i])
    return chosen
