"""Text queries over a run's keyframes: CLIP text-image similarity ranking and a contact sheet."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from mgslam.atomic import atomic_open
from mgslam.errors import MgslamError
from mgslam.loop.embedding import ClipEmbedder, load_clip
from mgslam.loop.index import KeyframeIndex

CELL = (240, 180)  # contact sheet cell: image width, height
CAPTION_H = 22
COLUMNS = 4


@dataclass
class Hit:
    """One ranked keyframe."""

    rank: int
    row: int
    frame: int
    timestamp: float
    pose: np.ndarray  # camera-to-world 4x4
    path: str
    score: float


def embedder_for(index: KeyframeIndex, where: Path) -> ClipEmbedder:
    """The CLIP model that produced ``index``; MgslamError if it used no CLIP or none loads."""
    if not index.is_clip:
        raise MgslamError(
            f"text queries need CLIP weights; this run used the weight-free {index.descriptor} "
            "descriptor (run again where open_clip weights can be loaded, see --clip-pretrained)",
            where,
        )
    model, pretrained = index.clip_model
    return load_clip(model, pretrained)


def rank(index: KeyframeIndex, text_embedding: np.ndarray, top: int) -> list[Hit]:
    """The ``top`` keyframes by cosine similarity to ``text_embedding``, best first."""
    scores = np.asarray(index.embeddings, dtype=np.float64) @ np.asarray(
        text_embedding, dtype=np.float64
    ).reshape(-1)
    order = np.argsort(-scores, kind="stable")[: max(top, 0)]
    return [
        Hit(
            rank + 1,
            int(r),
            int(index.frames[r]),
            float(index.timestamps[r]),
            index.poses[r],
            index.paths[r],
            float(scores[r]),
        )
        for rank, r in enumerate(order)
    ]


def query(index: KeyframeIndex, embedder: ClipEmbedder, text: str, top: int) -> list[Hit]:
    """Rank the keyframes of ``index`` for ``text``."""
    if len(index) == 0:
        return []
    return rank(index, embedder.embed_texts([text])[0], top)


def _cell_image(index: KeyframeIndex, hit: Hit, base: Path) -> np.ndarray:
    """The keyframe's image (from its file when it still exists, else the thumbnail), RGB."""
    image = None
    if hit.path:
        path = Path(hit.path)
        path = path if path.is_absolute() else base / path
        bgr = cv2.imread(str(path), cv2.IMREAD_COLOR) if path.is_file() else None
        if bgr is not None:
            image = bgr[:, :, ::-1]
    if image is None:
        image = index.thumbnails[hit.row]
    return cv2.resize(np.ascontiguousarray(image), CELL, interpolation=cv2.INTER_AREA)


def contact_sheet(index: KeyframeIndex, hits: list[Hit], out: Path, base: Path) -> None:
    """Write the hits as a PNG grid with rank, score and timestamp under each image."""
    if not hits:
        raise MgslamError("nothing to put on a contact sheet (no keyframes)", out)
    cols = min(COLUMNS, len(hits))
    rows = (len(hits) + cols - 1) // cols
    w, h = CELL
    sheet = np.full((rows * (h + CAPTION_H), cols * w, 3), 255, dtype=np.uint8)
    for i, hit in enumerate(hits):
        y, x = (i // cols) * (h + CAPTION_H), (i % cols) * w
        sheet[y : y + h, x : x + w] = _cell_image(index, hit, base)
        caption = f"#{hit.rank} {hit.score:.3f} t={hit.timestamp:.2f}s"
        cv2.putText(
            sheet, caption, (x + 4, y + h + 16), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (0, 0, 0), 1
        )
    ok, data = cv2.imencode(".png", np.ascontiguousarray(sheet[:, :, ::-1]))
    if not ok:
        raise MgslamError("cannot encode the contact sheet", out)
    try:
        with atomic_open(out, "wb") as handle:
            handle.write(data.tobytes())
    except OSError as exc:
        raise MgslamError(f"cannot write the contact sheet: {exc.strerror or exc}", out) from None
