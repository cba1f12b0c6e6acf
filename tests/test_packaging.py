"""A non-editable install ships configs/ and factors/ as mgslam.configs and mgslam.factors."""

from __future__ import annotations

import fnmatch
import importlib.util
import json
import os
import shutil
import subprocess
import sys
import tomllib
import zipfile
from importlib import resources
from pathlib import Path

import pytest

from mgslam.config import CONFIG_DIR, PRESETS, load_config
from mgslam.frontend.patchnet import DEFAULT_WEIGHTS

ROOT = Path(__file__).resolve().parents[1]
REPO_CONFIGS = ROOT / "configs"
YAML_NAMES = sorted(p.name for p in REPO_CONFIGS.glob("*.yaml"))


def _setuptools() -> dict:
    return tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"]


# top-level folders of the checkout and the package each is installed as
TOP_FOLDERS = {"mgslam": "mgslam", "configs": "mgslam.configs", "factors": "mgslam.factors"}


def _package_dirs() -> list[str]:
    """Every package folder (one with an ``__init__.py``) of TOP_FOLDERS, as installed, dotted."""
    names = []
    for top, package in TOP_FOLDERS.items():
        for init in (ROOT / top).rglob("__init__.py"):
            names.append(".".join((package, *init.parent.relative_to(ROOT / top).parts)))
    return sorted(names)


def _source_dir(package: str, package_dir: dict[str, str]) -> Path:
    """Where setuptools takes ``package`` from: the longest mapped prefix, else its dotted path."""
    parts = package.split(".")
    for n in range(len(parts), 0, -1):
        prefix = ".".join(parts[:n])
        if prefix in package_dir:
            return ROOT / package_dir[prefix] / Path(*parts[n:])
    return ROOT / package_dir.get("", ".") / Path(*parts)


def _install_layout(dest: Path) -> Path:
    """The files a wheel built from pyproject.toml holds, laid out under ``dest`` (no build)."""
    cfg = _setuptools()
    package_dir = cfg.get("package-dir", {})
    package_data = cfg.get("package-data", {})
    for package in cfg["packages"]:
        src = _source_dir(package, package_dir)
        out = dest / Path(*package.split("."))
        out.mkdir(parents=True, exist_ok=True)
        patterns = [
            "*.py",
            *package_data.get("", []),
            *package_data.get("*", []),
            *package_data.get(package, []),
        ]
        for file in src.iterdir():
            if file.is_file() and any(fnmatch.fnmatch(file.name, p) for p in patterns):
                shutil.copy2(file, out / file.name)
    return dest


def test_pyproject_maps_configs_and_factors_into_the_package() -> None:
    cfg = _setuptools()
    for top, package in TOP_FOLDERS.items():
        if top != "mgslam":
            assert cfg["package-dir"][package] == top
    assert "factors" not in cfg["packages"], "no generic top-level package name"
    assert (REPO_CONFIGS / "__init__.py").is_file(), "configs/ must be a regular package"
    patterns = cfg["package-data"]["mgslam.configs"]
    for name in YAML_NAMES:
        assert any(fnmatch.fnmatch(name, p) for p in patterns), f"{name} is not package data"
    # package-dir rules out packages.find, so the list must keep up with new package folders
    assert sorted(cfg["packages"]) == _package_dirs(), "pyproject packages list is out of date"


def test_every_preset_is_reachable_through_config_dir() -> None:
    assert YAML_NAMES and "default.yaml" in YAML_NAMES
    assert sorted(PRESETS) == sorted(Path(n).stem for n in YAML_NAMES)
    if importlib.util.find_spec("mgslam.configs") is not None:
        # an install that maps configs/ (a wheel, or an editable install made with this
        # pyproject.toml) must read it through the package, not the checkout's folder; a
        # checkout on sys.path beside another checkout's editable install reads its own
        packaged = Path(str(resources.files("mgslam.configs"))).resolve()
        own = Path(__file__).resolve().parents[1] / "configs"
        if packaged == own.resolve() or not (own / "default.yaml").is_file():
            assert str(CONFIG_DIR) == str(resources.files("mgslam.configs"))
        else:
            assert Path(str(CONFIG_DIR)).resolve() == own.resolve()
    for name in YAML_NAMES:
        resource = CONFIG_DIR / name
        assert resource.is_file(), f"{name} not reachable at {CONFIG_DIR}"
        assert resource.read_bytes() == (REPO_CONFIGS / name).read_bytes()


@pytest.mark.parametrize("preset", [Path(n).stem for n in YAML_NAMES])
def test_load_config_every_preset(preset: str) -> None:
    config = load_config(preset)
    assert sorted(config) == sorted(load_config())
    assert config.data.width > 0 and config.data.height > 0


def _load_all_presets(site: Path, cwd: Path) -> dict:
    """Load every preset in a fresh interpreter that imports mgslam from ``site`` only."""
    code = (
        "import json, mgslam.config as c, mgslam.factors as f\n"
        "from importlib import resources\n"
        "print(json.dumps({'module': c.__file__, 'factors': f.__file__,\n"
        "    'config_dir': str(c.CONFIG_DIR),\n"
        "    'resource': str(resources.files('mgslam.configs')),\n"
        "    'data': {p: c.load_config(p).to_dict()['data'] for p in c.PRESETS}}))\n"
    )
    env = {**os.environ, "PYTHONPATH": str(site)}
    out = subprocess.run(
        [sys.executable, "-c", code], cwd=cwd, env=env, capture_output=True, text=True, timeout=60
    )
    assert out.returncode == 0, out.stderr
    return json.loads(out.stdout.splitlines()[-1])


def test_installed_layout_loads_defaults_and_presets(tmp_path: Path) -> None:
    site = _install_layout(tmp_path / "site")
    assert sorted(p.name for p in (site / "mgslam" / "configs").glob("*.yaml")) == YAML_NAMES
    assert not (site / "configs").exists()
    got = _load_all_presets(site, tmp_path)
    assert Path(got["module"]).is_relative_to(site)
    assert got["factors"] == str(site / "mgslam" / "factors" / "__init__.py")
    assert got["config_dir"] == got["resource"] == str(site / "mgslam" / "configs")
    assert got["data"] == {p: load_config(p).to_dict()["data"] for p in PRESETS}


@pytest.mark.slow
def test_wheel_holds_configs_factors_weights_and_runs(tmp_path: Path) -> None:
    if importlib.util.find_spec("setuptools") is None or importlib.util.find_spec("pip") is None:
        pytest.skip("pip and setuptools are needed to build the wheel without network")
    src = tmp_path / "src"
    src.mkdir()
    for name in ("pyproject.toml", "README.md"):
        shutil.copy2(ROOT / name, src / name)
    for name in TOP_FOLDERS:
        shutil.copytree(ROOT / name, src / name, ignore=shutil.ignore_patterns("__pycache__"))
    weights = src / DEFAULT_WEIGHTS.parent.relative_to(ROOT)
    if not any(weights.glob("*.pt")):
        weights.mkdir(exist_ok=True)
        (weights / DEFAULT_WEIGHTS.name).write_bytes(b"stand-in")
    wheels = tmp_path / "wheels"
    cmd = [sys.executable, "-m", "pip", "wheel", ".", "--no-deps", "--no-build-isolation"]
    out = subprocess.run(
        [*cmd, "--no-index", "-w", str(wheels)],
        cwd=src,
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert out.returncode == 0, out.stdout + out.stderr
    (wheel,) = wheels.glob("mgslam-*.whl")
    with zipfile.ZipFile(wheel) as zf:
        names = set(zf.namelist())
        site = tmp_path / "site"
        zf.extractall(site)
    for name in YAML_NAMES:
        assert f"mgslam/configs/{name}" in names
    for file in (ROOT / "factors").glob("*.py"):
        assert f"mgslam/factors/{file.name}" in names
    assert not any(n.startswith(("configs/", "factors/")) for n in names)
    assert "mgslam/mapping/composite.cpp" in names  # the C++ compositor's source, built on use
    # the weights the package loads by default (a stand-in where the checkout ships none)
    for file in weights.glob("*.pt"):
        assert file.relative_to(src).as_posix() in names
    got = _load_all_presets(site, tmp_path)
    assert got["config_dir"] == str(site / "mgslam" / "configs")
    assert got["factors"] == str(site / "mgslam" / "factors" / "__init__.py")
    assert got["data"] == {p: load_config(p).to_dict()["data"] for p in PRESETS}
    # the unpacked wheel alone runs the main job, from a folder outside the checkout
    work = tmp_path / "elsewhere"
    work.mkdir()
    run = [sys.executable, "-m", "mgslam", "run", "--max-frames", "20", "--no-map", "--no-loop"]
    out = subprocess.run(
        [*run, "--quiet", "--out", str(work / "run")],
        cwd=work,
        env={**os.environ, "PYTHONPATH": str(site)},
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert out.returncode == 0, out.stdout + out.stderr
    summary = json.loads((work / "run" / "summary.json").read_text())
    assert summary["frames"] == 20
