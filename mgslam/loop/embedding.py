"""Global keyframe descriptors: CLIP image embeddings (open_clip) or a weight-free fallback.

CLIP weights are found in the local caches first; only when they are missing and the download
host answers within a few seconds does open_clip download them. Otherwise ``WeightsUnavailable``
says why in one line and the run uses ``GradientDescriptor`` (no weights, no text queries).
"""

from __future__ import annotations

import os
import urllib.request
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any, Protocol

import cv2
import numpy as np

from mgslam.errors import MgslamError

FALLBACK_DESCRIPTOR = "gradient-orientation-4x4x8"
PROBE_TIMEOUT_S = 3.0


class WeightsUnavailable(MgslamError):
    """The CLIP weights cannot be had here (not cached and no way to download them)."""


class ImageEmbedder(Protocol):
    """Maps RGB uint8 images to unit-norm rows; ``descriptor`` names what produced them."""

    descriptor: str
    supports_text: bool

    def embed_images(self, images: Sequence[np.ndarray]) -> np.ndarray: ...


def normalize_rows(x: np.ndarray) -> np.ndarray:
    """Rows scaled to unit L2 norm (zero rows stay zero)."""
    x = np.asarray(x, dtype=np.float32)
    norm = np.linalg.norm(x, axis=-1, keepdims=True)
    return x / np.maximum(norm, 1e-12)


class GradientDescriptor:
    """Weight-free place descriptor: gradient-orientation histograms on a 4x4 grid (128 values).

    The grey image is shrunk to 128x96; per cell, 8 unsigned orientation bins weighted by the
    gradient magnitude, each cell L2-normalized, square-rooted (Hellinger), then the whole
    vector made zero-mean and unit-norm. Nearby views score about 0.75-0.95, views of other
    parts of the synthetic room mostly below 0.5 (see tools/loop_thresholds.py).
    """

    descriptor = FALLBACK_DESCRIPTOR
    supports_text = False
    size = (128, 96)
    grid = (4, 4)
    bins = 8

    def embed_one(self, image: np.ndarray) -> np.ndarray:
        img = np.asarray(image)
        grey = cv2.cvtColor(img, cv2.COLOR_RGB2GRAY) if img.ndim == 3 else img
        g = cv2.resize(grey.astype(np.float32), self.size, interpolation=cv2.INTER_AREA)
        gx = cv2.Sobel(g, cv2.CV_32F, 1, 0)
        gy = cv2.Sobel(g, cv2.CV_32F, 0, 1)
        magnitude = np.hypot(gx, gy)
        angle = np.mod(np.arctan2(gy, gx), np.pi) * (self.bins / np.pi)
        bins = np.minimum(angle.astype(np.int64), self.bins - 1)
        cols, rows = self.grid
        h, w = g.shape
        cell = (np.arange(h)[:, None] * rows // h) * cols + np.arange(w)[None, :] * cols // w
        hist = np.bincount(
            (cell * self.bins + bins).ravel(),
            magnitude.ravel(),
            minlength=rows * cols * self.bins,
        ).reshape(rows * cols, self.bins)
        hist /= np.maximum(np.linalg.norm(hist, axis=1, keepdims=True), 1e-9)
        vector = np.sqrt(hist).ravel()
        return normalize_rows((vector - vector.mean())[None])[0]

    def embed_images(self, images: Sequence[np.ndarray]) -> np.ndarray:
        if len(images) == 0:
            return np.zeros((0, self.grid[0] * self.grid[1] * self.bins), dtype=np.float32)
        return np.stack([self.embed_one(im) for im in images])


class ClipEmbedder:
    """An open_clip model with its image transform and tokenizer; embeds images and texts."""

    supports_text = True

    def __init__(
        self,
        model: Any,
        preprocess: Callable[[Any], Any],
        tokenizer: Callable[[list[str]], Any],
        model_name: str,
        pretrained: str,
        device: str | None = None,
    ):
        import torch

        self.device = device or ("cuda" if torch.cuda.is_available() else "cpu")
        self.model = model.to(self.device).eval()
        self.preprocess = preprocess
        self.tokenizer = tokenizer
        self.model_name = model_name
        self.pretrained = pretrained
        self.descriptor = f"clip:{model_name}:{pretrained}"

    def embed_images(self, images: Sequence[np.ndarray]) -> np.ndarray:
        import torch
        from PIL import Image

        if len(images) == 0:
            return np.zeros((0, 0), dtype=np.float32)
        batch = torch.stack([self.preprocess(Image.fromarray(np.asarray(im))) for im in images])
        with torch.no_grad():
            features = self.model.encode_image(batch.to(self.device))
        return normalize_rows(features.float().cpu().numpy())

    def embed_texts(self, texts: Sequence[str]) -> np.ndarray:
        import torch

        tokens = self.tokenizer(list(texts))
        with torch.no_grad():
            features = self.model.encode_text(tokens.to(self.device))
        return normalize_rows(features.float().cpu().numpy())


# ------------------------------------------------------------------------------ loading


def _looks_like_path(pretrained: str) -> bool:
    return (
        os.sep in pretrained
        or pretrained.startswith((".", "~"))
        or pretrained.endswith((".pt", ".pth", ".bin", ".safetensors", ".ckpt"))
    )


def _cached_hf_file(hf_hub: str, cache_dir: str | None) -> str | None:
    """The local copy of an open_clip ``hf_hub`` entry ('org/repo/' or 'org/repo/file')."""
    from huggingface_hub import try_to_load_from_cache
    from open_clip.constants import HF_SAFE_WEIGHTS_NAME, HF_WEIGHTS_NAME

    if hf_hub.endswith("/"):
        repo, names = hf_hub.rstrip("/"), [HF_SAFE_WEIGHTS_NAME, HF_WEIGHTS_NAME]
    else:
        repo, filename = os.path.split(hf_hub)
        names = [f"{os.path.splitext(filename)[0]}.safetensors", filename]
    for name in names:
        hit = try_to_load_from_cache(repo, name, cache_dir=cache_dir)
        if isinstance(hit, str) and os.path.isfile(hit):
            return hit
    return None


def _cached_url_file(url: str, cache_dir: str | None) -> str | None:
    root = Path(cache_dir) if cache_dir else Path("~/.cache/clip").expanduser()
    target = root / os.path.basename(url)
    return str(target) if target.is_file() else None


def _reachable(cfg: Mapping[str, Any], timeout: float) -> str | None:
    """None when the weights' download host answers within ``timeout`` s, else why not."""
    hf_hub, url = cfg.get("hf_hub", ""), cfg.get("url", "")
    if hf_hub:
        import huggingface_hub
        from huggingface_hub import constants

        if constants.HF_HUB_OFFLINE:
            return "HF_HUB_OFFLINE is set"
        repo = hf_hub.rstrip("/") if hf_hub.endswith("/") else os.path.split(hf_hub)[0]
        try:
            huggingface_hub.model_info(repo, timeout=timeout)
        except Exception as exc:  # noqa: BLE001 - any failure means: no download here
            return f"the Hugging Face Hub cannot be reached ({type(exc).__name__})"
        return None
    if url:
        try:
            urllib.request.urlopen(urllib.request.Request(url, method="HEAD"), timeout=timeout)
        except Exception as exc:  # noqa: BLE001
            return f"{url} cannot be reached ({type(exc).__name__})"
        return None
    return "the pretrained entry names no download source"


def load_clip(
    model_name: str,
    pretrained: str,
    device: str | None = None,
    cache_dir: str | None = None,
    timeout: float = PROBE_TIMEOUT_S,
) -> ClipEmbedder:
    """The open_clip model ``model_name`` with weights ``pretrained`` (a tag or a checkpoint file).

    Raises ``WeightsUnavailable`` (fast) where the weights are neither cached nor downloadable,
    ``MgslamError`` for an unknown model, tag or checkpoint file.
    """
    import open_clip

    if model_name not in open_clip.list_models():
        raise MgslamError(f"unknown CLIP model {model_name!r} (see open_clip.list_models())")
    if not pretrained:
        raise WeightsUnavailable(
            f"no CLIP weights configured for {model_name} (loop.clip_pretrained)"
        )
    options: dict[str, Any] = {}
    if _looks_like_path(pretrained) or os.path.isfile(pretrained):
        checkpoint = os.path.expanduser(pretrained)
        if not os.path.isfile(checkpoint):
            raise MgslamError("no such CLIP checkpoint file", pretrained)
        source = checkpoint
    else:
        cfg = open_clip.get_pretrained_cfg(model_name, pretrained)
        if not cfg:
            known = ", ".join(open_clip.list_pretrained_tags_by_model(model_name)) or "none"
            raise MgslamError(
                f"unknown pretrained tag {pretrained!r} of CLIP model {model_name} (known: {known})"
            )
        cached = (
            _cached_hf_file(cfg["hf_hub"], cache_dir)
            if cfg.get("hf_hub")
            else _cached_url_file(cfg.get("url", ""), cache_dir)
            if cfg.get("url")
            else None
        )
        if cached is None:
            why = _reachable(cfg, timeout)
            if why is not None:
                raise WeightsUnavailable(
                    f"CLIP weights {model_name}/{pretrained} are not cached and {why}"
                )
            source = pretrained  # open_clip downloads them
        else:
            source = cached
            options = {
                "image_mean": cfg.get("mean"),
                "image_std": cfg.get("std"),
                "force_quick_gelu": bool(cfg.get("quick_gelu", False)),
            }
    try:
        model, _, preprocess = open_clip.create_model_and_transforms(
            model_name, pretrained=source, cache_dir=cache_dir, **options
        )
        tokenizer = open_clip.get_tokenizer(model_name)
    except Exception as exc:  # noqa: BLE001 - open_clip raises RuntimeError, OSError, KeyError...
        if source != pretrained or os.path.isfile(source):
            raise MgslamError(f"cannot load CLIP weights: {exc}", source) from None
        raise WeightsUnavailable(f"CLIP weights {model_name}/{pretrained}: {exc}") from None
    return ClipEmbedder(model, preprocess, tokenizer, model_name, pretrained, device)


def make_embedder(
    config: Mapping[str, Any], warn: Callable[[str], None], cache_dir: str | None = None
) -> ImageEmbedder:
    """The descriptor of the loop section: CLIP, or the weight-free one with a one-line ``warn``."""
    kind = config["descriptor"]
    if kind == "gradient":
        return GradientDescriptor()
    if kind != "clip":
        raise MgslamError(f"loop.descriptor must be 'clip' or 'gradient', got {kind!r}")
    try:
        return load_clip(config["clip_model"], config["clip_pretrained"], cache_dir=cache_dir)
    except WeightsUnavailable as exc:
        warn(
            f"note: {exc}; loop closure uses the weight-free {FALLBACK_DESCRIPTOR} descriptor "
            "(text queries need CLIP weights)"
        )
        return GradientDescriptor()
