"""The keyframe index of a run: timestamps, poses, image paths, embeddings, small thumbnails.

One ``.npz`` file in the run folder (written atomically); ``mgslam query`` reads it.
"""

from __future__ import annotations

import json
import zipfile
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from mgslam.atomic import atomic_open
from mgslam.errors import MgslamError

INDEX_NAME = "keyframes_index.npz"
INDEX_VERSION = 1
THUMB_SIZE = (80, 60)  # width, height of the stored thumbnails


def thumbnail(image: np.ndarray) -> np.ndarray:
    """A ``THUMB_SIZE`` RGB uint8 copy of ``image`` (for contact sheets without the images)."""
    img = np.asarray(image)
    if img.ndim == 2:
        img = np.repeat(img[:, :, None], 3, axis=2)
    return cv2.resize(img, THUMB_SIZE, interpolation=cv2.INTER_AREA).astype(np.uint8)


@dataclass
class KeyframeIndex:
    """Per keyframe (rows in the same order): frame id, timestamp, pose, path, embedding."""

    descriptor: str
    frames: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=np.int64))
    timestamps: np.ndarray = field(default_factory=lambda: np.zeros(0))
    poses: np.ndarray = field(default_factory=lambda: np.zeros((0, 4, 4)))  # camera-to-world
    paths: list[str] = field(default_factory=list)  # "" where the frame had no image file
    embeddings: np.ndarray = field(default_factory=lambda: np.zeros((0, 0), dtype=np.float32))
    thumbnails: np.ndarray = field(
        default_factory=lambda: np.zeros((0, THUMB_SIZE[1], THUMB_SIZE[0], 3), dtype=np.uint8)
    )

    def __len__(self) -> int:
        return len(self.frames)

    @property
    def is_clip(self) -> bool:
        return self.descriptor.startswith("clip:")

    @property
    def clip_model(self) -> tuple[str, str]:
        """``(model name, pretrained)`` of a CLIP descriptor ``clip:<model>:<pretrained>``."""
        if not self.is_clip:
            raise ValueError(f"descriptor {self.descriptor!r} is not CLIP")
        _, model, pretrained = self.descriptor.split(":", 2)
        return model, pretrained

    def write(self, path: str | Path) -> None:
        """Write the index atomically."""
        meta = {"version": INDEX_VERSION, "descriptor": self.descriptor, "paths": self.paths}
        with atomic_open(path, "wb") as handle:
            np.savez(
                handle,
                meta=np.array(json.dumps(meta)),
                frames=np.asarray(self.frames, dtype=np.int64),
                timestamps=np.asarray(self.timestamps, dtype=np.float64),
                poses=np.asarray(self.poses, dtype=np.float64).reshape(-1, 4, 4),
                embeddings=np.asarray(self.embeddings, dtype=np.float32),
                thumbnails=np.asarray(self.thumbnails, dtype=np.uint8),
            )

    @classmethod
    def read(cls, path: str | Path) -> KeyframeIndex:
        """Read an index; MgslamError naming the file where it is missing or damaged."""
        path = Path(path)
        if not path.is_file():
            raise MgslamError("no keyframe index (was loop closure enabled in this run?)", path)
        try:
            with np.load(path, allow_pickle=False) as data:
                meta = json.loads(str(data["meta"]))
                arrays = {
                    k: data[k]
                    for k in ("frames", "timestamps", "poses", "embeddings", "thumbnails")
                }
        except (OSError, ValueError, KeyError, zipfile.BadZipFile, json.JSONDecodeError) as exc:
            raise MgslamError(f"not a keyframe index: {exc}", path) from None
        if meta.get("version") != INDEX_VERSION:
            raise MgslamError(
                f"keyframe index version {meta.get('version')} is not supported", path
            )
        n = len(arrays["frames"])
        sizes = {len(v) for v in arrays.values()} | {len(meta["paths"])}
        if sizes != {n}:
            raise MgslamError("keyframe index is inconsistent (row counts differ)", path)
        return cls(descriptor=meta["descriptor"], paths=list(meta["paths"]), **arrays)
