"""Resolve mgslam's dependencies for every Python that pyproject.toml admits, installing nothing.

    .venv/bin/python tools/check_pythons.py [--extras test] [--pythons 3.10 3.11 ...]

For each CPython minor release in ``--pythons`` the tool asks pip to resolve the project's
dependencies (and the named extras) as wheels for that Python on this platform
(``pip install --dry-run --ignore-installed --only-binary=:all: --python-version X``; it needs
the package index, not a download of the wheels). It prints one line per Python: admitted or not
by ``requires-python``, resolved or not, and the versions of the heaviest dependencies. Exit
status 1 when an admitted Python does not resolve, so ``requires-python`` must only admit
Pythons that every dependency ships wheels for; a Python outside the range that resolves is
reported as a hint to widen it.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import tomllib
from pathlib import Path

from packaging.specifiers import SpecifierSet

ROOT = Path(__file__).resolve().parents[1]
CANDIDATES = ("3.10", "3.11", "3.12", "3.13", "3.14")
# the dependencies whose versions the report names (the ones that ship compiled wheels)
SHOWN = ("torch", "torchvision", "gtsam", "open3d", "pycolmap", "numpy", "opencv-python-headless")


def project_requirements(pyproject: Path, extras: list[str]) -> tuple[SpecifierSet, list[str]]:
    """``requires-python`` and the requirement strings of the dependencies and ``extras``."""
    project = tomllib.loads(pyproject.read_text())["project"]
    requirements = list(project["dependencies"])
    optional = project.get("optional-dependencies", {})
    for extra in extras:
        if extra not in optional:
            raise SystemExit(f"check_pythons: no extra {extra!r} in {pyproject}")
        requirements += optional[extra]
    return SpecifierSet(project["requires-python"]), requirements


def resolve(python: str, requirements: list[str]) -> tuple[dict[str, str] | None, str]:
    """The versions pip would install for ``python`` (None where it cannot), and its last words."""
    with tempfile.TemporaryDirectory() as work:
        report = Path(work) / "report.json"
        cmd = [
            sys.executable,
            "-m",
            "pip",
            "install",
            "--dry-run",
            "--ignore-installed",
            "--only-binary=:all:",
            "--python-version",
            python,
            "--target",
            str(Path(work) / "target"),
            "--report",
            str(report),
            "--quiet",
            *requirements,
        ]
        out = subprocess.run(cmd, capture_output=True, text=True)
        if out.returncode != 0 or not report.exists():
            errors = [line for line in out.stderr.splitlines() if "ERROR" in line]
            return None, (errors or out.stderr.strip().splitlines() or ["pip failed"])[-1]
        items = json.loads(report.read_text())["install"]
    versions = {i["metadata"]["name"].lower(): i["metadata"]["version"] for i in items}
    return versions, ""


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(
        description=__doc__.splitlines()[0], formatter_class=argparse.ArgumentDefaultsHelpFormatter
    )
    p.add_argument("--pythons", nargs="+", default=list(CANDIDATES), help="minor releases")
    p.add_argument("--extras", nargs="*", default=[], help="extras to resolve as well")
    p.add_argument("--pyproject", type=Path, default=ROOT / "pyproject.toml", help="project file")
    args = p.parse_args(argv)
    admitted, requirements = project_requirements(args.pyproject, args.extras)
    failed = []
    for python in args.pythons:
        inside = admitted.contains(f"{python}.0")
        versions, error = resolve(python, requirements)
        state = "admitted" if inside else "not admitted"
        if versions is None:
            print(f"Python {python} ({state}): does not resolve: {error}")
            if inside:
                failed.append(python)
            continue
        shown = ", ".join(f"{n} {versions[n]}" for n in SHOWN if n in versions)
        hint = "" if inside else ", though requires-python does not admit it"
        print(f"Python {python} ({state}): resolves{hint}: {shown}")
    if failed:
        print(f"check_pythons: requires-python {admitted} admits {', '.join(failed)}, which do not")
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
