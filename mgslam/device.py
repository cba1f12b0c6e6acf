"""The torch device of the mapper, the rasterizer and the patch network (``run.device``)."""

from __future__ import annotations

from typing import Any

from mgslam.errors import MgslamError

DEVICES = ("auto", "cpu", "cuda")


def cuda_available() -> bool:
    """Whether torch sees a CUDA device (False where torch has no CUDA build)."""
    import torch

    try:
        return bool(torch.cuda.is_available())
    except Exception:  # a broken driver reads as no GPU
        return False


def resolve_device(name: str) -> Any:
    """``auto`` (CUDA where available, else CPU), ``cpu`` or ``cuda`` as a ``torch.device``;
    ``cuda`` without CUDA is a user error (one line, exit status 2)."""
    import torch

    if name not in DEVICES:
        raise MgslamError(f"device {name!r} is not known (known: {', '.join(DEVICES)})")
    if name == "auto":
        return torch.device("cuda" if cuda_available() else "cpu")
    if name == "cuda" and not cuda_available():
        raise MgslamError("device 'cuda' requested but torch sees no CUDA GPU (use --device cpu)")
    return torch.device(name)
