"""The C++ compositor (``composite.cpp``): the torch compositor's sums, a tile at a time.

Compiled on first use by torch's extension loader (g++ and ninja; cached under
``~/.cache/torch_extensions``, one folder per source, flags and virtual environment;
``tools/setup.sh`` builds it).
Where it cannot be built, or with ``MGSLAM_NATIVE=0``, rendering on a CPU keeps the pure-torch
compositor (the reference the tests compare it with), several times slower.

    python -m mgslam.mapping.native    # build it now; says how long it took or why it failed
"""

from __future__ import annotations

import hashlib
import os
import shutil
import sys
import threading
import time
from pathlib import Path
from typing import Any

import torch
from torch import Tensor

from mgslam.simd import cpu_flags

SOURCE = Path(__file__).with_name("composite.cpp")
_lock = threading.Lock()
_state: dict[str, Any] = {}


def load(report: bool = True) -> Any | None:
    """The compiled module, or None (the reason in ``unavailable_reason()``, said once on
    stderr where ``report``)."""
    with _lock:
        if "module" not in _state:
            _state["module"], _state["reason"] = _build()
            if _state["reason"] and report:
                print(
                    f"mgslam: C++ compositor unavailable ({_state['reason']}); "
                    "mapping renders with the slower torch compositor",
                    file=sys.stderr,
                )
        return _state["module"]


def unavailable_reason() -> str | None:
    load(report=False)
    return _state.get("reason")


def _cpu_flags() -> tuple[str, list[str]]:
    """The build's name suffix and flags: AVX2 and FMA where this CPU has them."""
    return ("_avx2", ["-mavx2", "-mfma"]) if {"avx2", "fma"} <= cpu_flags() else ("", [])


def _build_directory(cflags: list[str]) -> Path:
    """One build folder per source file (its content and its place: torch's loader rebuilds where
    the path in build.ninja changes), flags and environment (whose torch headers it compiles
    against), so that two checkouts or virtual environments do not rebuild each other's."""
    root = os.environ.get("TORCH_EXTENSIONS_DIR") or Path.home() / ".cache" / "torch_extensions"
    place = [str(SOURCE.resolve()), *cflags, sys.prefix]
    key = hashlib.sha1(SOURCE.read_bytes() + " ".join(place).encode())
    return Path(root) / f"mgslam_composite_{key.hexdigest()[:12]}"


def _build() -> tuple[Any | None, str | None]:
    if os.environ.get("MGSLAM_NATIVE", "1") == "0":
        return None, "MGSLAM_NATIVE=0"
    if shutil.which("ninja") is None:  # pip's ninja lies beside this interpreter
        os.environ["PATH"] = f"{Path(sys.executable).parent}{os.pathsep}{os.environ['PATH']}"
    suffix, flags = _cpu_flags()
    # -ffast-math: vectorized exp; the sums match the torch compositor's to ~1e-6
    cflags = ["-O3", "-fopenmp", "-ffast-math", *flags]
    try:
        from torch.utils.cpp_extension import load as load_extension

        build = _build_directory(cflags)
        build.mkdir(parents=True, exist_ok=True)
        module = load_extension(
            "mgslam_composite" + suffix,
            [str(SOURCE)],
            extra_cflags=cflags,
            extra_ldflags=["-fopenmp"],
            build_directory=str(build),
            verbose=False,
        )
    except Exception as exc:  # no compiler, no ninja, a build error: keep the torch path
        first = str(exc).strip().splitlines()
        return None, f"{type(exc).__name__}: {first[0] if first else ''}"[:200]
    return module, None


def compositor(features: Tensor, fallback: Any) -> Any:
    """``NativeComposite`` for CPU float32 ``features`` where it builds, else ``fallback``."""
    cpu = features.device.type == "cpu" and features.dtype == torch.float32
    return NativeComposite if cpu and load() is not None else fallback


def tile_lists(
    order: Tensor, x0: Tensor, y0: Tensor, nx: Tensor, ny: Tensor, tiles_x: int, n_tiles: int
) -> tuple[Tensor, Tensor, Tensor] | None:
    """Each tile's Gaussians in ``order`` (``rasterizer._bin``'s sort, by counting) as (gauss,
    start, count), for CPU tensors where the module builds; else None."""
    module = load() if order.device.type == "cpu" else None
    if module is None:
        return None
    args = [t.long().contiguous() for t in (order, x0, y0, nx, ny)]
    return tuple(module.tile_lists(*args, tiles_x, n_tiles))


class NativeComposite(torch.autograd.Function):
    """``rasterizer._Composite`` computed by the C++ module (CPU float32 tensors); the same
    inputs: means2d, conics, opacities, features, background, bins, width, height."""

    @staticmethod
    def forward(ctx: Any, *inputs: Any) -> tuple[Tensor, Tensor]:  # type: ignore[override]
        *per_gaussian, background, bins, width, height = inputs
        module = load()
        tensors = [t.detach().float().contiguous() for t in per_gaussian]
        layout = (bins.gauss.contiguous(), bins.start.contiguous(), bins.count.contiguous())
        shape = (bins.tiles_x, bins.tiles_y, bins.tile_size, width, height)
        acc, t_final = module.forward(*tensors, *layout, *shape)
        ctx.save_for_backward(*tensors, background, t_final, *layout)
        ctx.shape = shape
        return acc + t_final[..., None] * background, t_final

    @staticmethod
    def backward(ctx: Any, grad_out: Tensor, grad_t: Tensor):  # type: ignore[override]
        *tensors, background, t_final, gauss, start, count = ctx.saved_tensors
        grad_out = grad_out.float().contiguous()
        tail = (t_final * ((grad_out * background).sum(-1) + grad_t)).contiguous()
        d_means, d_conics, d_opac, d_feat = load().backward(
            *tensors, gauss, start, count, *ctx.shape, grad_out, tail
        )
        d_bg = (grad_out * t_final[..., None]).sum((0, 1))
        return d_means, d_conics, d_opac, d_feat, d_bg, None, None, None


def main() -> int:
    t = time.perf_counter()
    if load(report=False) is None:
        print(f"C++ compositor unavailable: {unavailable_reason()}", file=sys.stderr)
        return 1
    print(f"C++ compositor ready ({time.perf_counter() - t:.1f} s)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
