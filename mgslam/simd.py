"""One SIMD level for the numeric libraries, so that a run gives the same figures on any x86-64
CPU with AVX2, with AVX-512 or without.

numpy, OpenBLAS (numpy's and scipy's copies) and OpenCV choose their kernels by the CPU when
they load. AVX-512 kernels sum in another order than AVX2 ones, and tracking, chaotic over
hundreds of frames, turns that last-bit difference into another trajectory: on an AVX-512 CPU
kitti_clip1 (seed 0) gave 2.85 cm, and 3.06 cm held to AVX2 as a CPU without AVX-512 gives; the
built-in synthetic sequences rendered differently too. Where the CPU has AVX-512, ``pin_avx2``
sets the environment variables that hold those libraries to their AVX2 kernels (defaults only: a
variable the caller set stays). torch is left free: the default tracking does not use it, and the
mapper (timed, so not repeatable anyway) keeps its fastest kernels. It must run before the
libraries load: ``mgslam/__init__.py`` calls it, so it holds wherever ``mgslam`` is imported
before numpy (the ``mgslam`` command, the tools, the tests). ``MGSLAM_NATIVE_SIMD=1`` leaves every
library its own choice.
"""

from __future__ import annotations

import os
from collections.abc import MutableMapping
from pathlib import Path

# variable -> value that keeps its library at AVX2 (names as each library spells them; numpy 2)
AVX2_ONLY = {
    "OPENBLAS_CORETYPE": "Haswell",
    "NPY_DISABLE_CPU_FEATURES": "X86_V4 AVX512_ICL AVX512_SPR",
    "OPENCV_CPU_DISABLE": "AVX512-SKX,AVX512-CLX",
}


def cpu_flags(cpuinfo: Path = Path("/proc/cpuinfo")) -> set[str]:
    """The CPU's feature flags (Linux); empty where they cannot be read."""
    try:
        with cpuinfo.open() as f:
            for line in f:
                if line.startswith("flags"):
                    return set(line.partition(":")[2].split())
    except OSError:
        pass
    return set()


def pin_avx2(environ: MutableMapping[str, str] = os.environ, flags: set[str] | None = None) -> bool:
    """Hold the libraries to AVX2 kernels where the CPU has AVX-512; True if it did."""
    if environ.get("MGSLAM_NATIVE_SIMD", "").strip() not in ("", "0"):
        return False
    flags = cpu_flags() if flags is None else flags
    if not {"avx512f", "avx2", "fma"} <= flags:
        return False
    for name, value in AVX2_ONLY.items():
        environ.setdefault(name, value)
    return True


def simd_level(
    environ: MutableMapping[str, str] = os.environ, flags: set[str] | None = None
) -> str:
    """The SIMD level numpy runs at here: 'avx512', 'avx512 held to avx2' (numpy's AVX-512
    kernels disabled, as ``pin_avx2`` does), 'avx2' or 'other'."""
    flags = cpu_flags() if flags is None else flags
    if "avx512f" in flags:
        return "avx512 held to avx2" if environ.get("NPY_DISABLE_CPU_FEATURES") else "avx512"
    return "avx2" if "avx2" in flags else "other"
