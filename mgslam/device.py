"""The torch device of the mapper, the rasterizer and the patch network (``run.device``)."""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager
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


@contextmanager
def torch_threads(n: int) -> Iterator[None]:
    """torch's intra-op threads set to ``n`` (> 0) for the block, then restored (OpenMP keeps the
    setting per calling thread: the mapper's worker and the caller's refinement set their own)."""
    import torch

    if n <= 0:
        yield
        return
    old = torch.get_num_threads()
    torch.set_num_threads(n)
    try:
        yield
    finally:
        torch.set_num_threads(old)
