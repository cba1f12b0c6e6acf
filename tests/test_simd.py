"""The SIMD pin: every library held to AVX2 kernels where the CPU has AVX-512, and nowhere else."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

from mgslam.simd import AVX2_ONLY, cpu_flags, pin_avx2, simd_level

AVX512_CPU = {"sse2", "avx", "avx2", "fma", "avx512f", "avx512bw"}


def test_an_avx512_cpu_gets_every_variable_and_the_callers_own_values_stay() -> None:
    env = {"OPENBLAS_CORETYPE": "Zen"}
    assert pin_avx2(env, AVX512_CPU)
    assert env["OPENBLAS_CORETYPE"] == "Zen"
    for name, value in AVX2_ONLY.items():
        if name != "OPENBLAS_CORETYPE":
            assert env[name] == value


def test_no_avx512_or_the_opt_out_leaves_the_environment_alone() -> None:
    env: dict[str, str] = {}
    assert not pin_avx2(env, {"sse2", "avx", "avx2", "fma"})
    assert not pin_avx2(env, set())
    assert env == {}
    env = {"MGSLAM_NATIVE_SIMD": "1"}
    assert not pin_avx2(env, AVX512_CPU)
    assert env == {"MGSLAM_NATIVE_SIMD": "1"}


def test_simd_level_says_whether_the_pin_holds_numpy() -> None:
    env: dict[str, str] = {}
    assert simd_level(env, AVX512_CPU) == "avx512"
    pin_avx2(env, AVX512_CPU)
    assert simd_level(env, AVX512_CPU) == "avx512 held to avx2"
    assert simd_level({}, {"sse2", "avx", "avx2", "fma"}) == "avx2"
    assert simd_level({}, {"sse2"}) == "other"


def test_cpu_flags_read_the_first_flags_line(tmp_path: Path) -> None:
    info = tmp_path / "cpuinfo"
    info.write_text("processor\t: 0\nflags\t\t: fpu sse2 avx2 fma avx512f\n\nflags\t: other\n")
    assert cpu_flags(info) == {"fpu", "sse2", "avx2", "fma", "avx512f"}
    assert cpu_flags(tmp_path / "missing") == set()


def test_importing_mgslam_first_holds_numpy_to_avx2_on_an_avx512_cpu() -> None:
    """In a fresh interpreter that imports mgslam before numpy (as the mgslam command does),
    numpy's AVX-512 level is off on an AVX-512 CPU; with the opt-out it is on."""
    if not {"avx512f", "avx2", "fma"} <= cpu_flags():
        pytest.skip("this CPU has no AVX-512: there is nothing to hold back")
    code = (
        "import mgslam, numpy\n"
        "from numpy._core._multiarray_umath import __cpu_features__ as f\n"
        "print(f.get('X86_V4', f.get('AVX512_SKX')))"
    )
    base = {k: v for k, v in os.environ.items() if k not in AVX2_ONLY}
    base.pop("MGSLAM_NATIVE_SIMD", None)

    def x86_v4(env: dict[str, str]) -> str:
        run = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env)
        assert run.returncode == 0, run.stderr
        return run.stdout.strip()

    assert x86_v4(base) == "False"
    assert x86_v4({**base, "MGSLAM_NATIVE_SIMD": "1"}) == "True"
