"""``pip install .`` (not editable) into a fresh virtual environment runs a short tracking run
from another folder. Slow (it installs torch and every other dependency: minutes) and opt-in:

    MGSLAM_INSTALL_TEST=1 .venv/bin/python -m pytest -q tests/test_install.py

The environment takes the exact versions of constraints.txt, as tools/setup.sh does.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]

pytestmark = [
    pytest.mark.slow,
    pytest.mark.skipif(
        os.environ.get("MGSLAM_INSTALL_TEST") != "1",
        reason="installs every dependency into a fresh venv; set MGSLAM_INSTALL_TEST=1",
    ),
]


def _copy_source(dest: Path) -> Path:
    """The files a source distribution holds, without the checkout's caches and runs."""
    ignore = shutil.ignore_patterns("__pycache__", ".venv", "runs", ".git", "*.egg-info", "build")
    shutil.copytree(ROOT, dest, ignore=ignore)
    return dest


def test_fresh_venv_install_runs_tracking(tmp_path: Path) -> None:
    src = _copy_source(tmp_path / "src")
    venv = tmp_path / "venv"
    subprocess.run([sys.executable, "-m", "venv", str(venv)], check=True, timeout=120)
    python = venv / "bin" / "python"
    pip = [str(python), "-m", "pip", "install", "-q", "-c", str(src / "constraints.txt")]
    out = subprocess.run([*pip, str(src)], capture_output=True, text=True, timeout=3000)
    assert out.returncode == 0, out.stdout[-3000:] + out.stderr[-3000:]
    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "VIRTUAL_ENV")}
    run = [str(venv / "bin" / "mgslam"), "run", "--max-frames", "20", "--no-map", "--quiet"]
    out = subprocess.run(
        [*run, "--out", str(elsewhere / "run")],
        cwd=elsewhere,
        env=env,
        capture_output=True,
        text=True,
        timeout=900,
    )
    assert out.returncode == 0, out.stdout[-3000:] + out.stderr[-3000:]
    summary = json.loads((elsewhere / "run" / "summary.json").read_text())
    assert summary["frames"] == 20
    where = subprocess.run(
        [str(python), "-c", "import mgslam; print(mgslam.__file__)"],
        cwd=elsewhere,
        env=env,
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert Path(where.stdout.strip()).is_relative_to(venv), "mgslam came from elsewhere"
