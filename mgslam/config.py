"""Configuration: YAML files in configs/ merged with user files and command-line overrides.

Every key must exist in ``configs/default.yaml``; values keep the default's type.

The YAML files live in the repository's top-level ``configs/`` folder, which pyproject.toml installs
as the package ``mgslam.configs`` (a wheel holds them under ``mgslam/configs/``).
"""

from __future__ import annotations

import copy
from collections.abc import Iterable, Mapping
from importlib import resources
from importlib.resources.abc import Traversable
from pathlib import Path
from typing import Any

import yaml

from mgslam.errors import MgslamError


def _config_dir() -> Traversable:
    """Where the YAML files are: the ``mgslam.configs`` package data, else the checkout's folder.

    The fallback serves a source checkout on ``sys.path`` and an editable install made before
    pyproject.toml mapped ``configs/`` onto ``mgslam.configs``: neither can import it.
    """
    try:
        return resources.files("mgslam.configs")
    except ModuleNotFoundError:
        return Path(__file__).resolve().parents[1] / "configs"


CONFIG_DIR = _config_dir()
PRESETS = ("default", "tum", "euroc", "replica", "scannet", "kitti", "synthetic")


class Config(dict):
    """A nested dict whose sections and values can also be read as attributes."""

    def __getattr__(self, name: str) -> Any:
        try:
            value = self[name]
        except KeyError:
            raise AttributeError(name) from None
        return Config(value) if isinstance(value, dict) and not isinstance(value, Config) else value

    def to_dict(self) -> dict[str, Any]:
        return copy.deepcopy(dict(self))


def _load_yaml(path: Path | Traversable) -> dict[str, Any]:
    if not path.is_file():
        raise MgslamError("no such config file", path)
    try:
        data = yaml.safe_load(path.read_text())
    except yaml.YAMLError as exc:
        mark = getattr(exc, "problem_mark", None)
        line = None if mark is None else mark.line + 1
        raise MgslamError(
            f"config does not parse: {getattr(exc, 'problem', exc)}", path, line
        ) from None
    except (OSError, UnicodeDecodeError) as exc:
        raise MgslamError(f"cannot read config: {exc}", path) from None
    if data is None:
        return {}
    if not isinstance(data, dict):
        raise MgslamError("config must be a mapping of sections", path)
    return data


def _coerce(value: Any, default: Any, key: str, source: str) -> Any:
    """``value`` checked against the type of ``default``."""
    if isinstance(default, bool):
        if isinstance(value, bool):
            return value
    elif isinstance(default, int):
        if isinstance(value, int) and not isinstance(value, bool):
            return value
    elif isinstance(default, float):
        if isinstance(value, (int, float)) and not isinstance(value, bool):
            return float(value)
    elif isinstance(default, str):
        if isinstance(value, str):
            return value
    elif isinstance(default, list):
        if isinstance(value, list):
            return value
    raise MgslamError(
        f"{key} must be {type(default).__name__}, got {type(value).__name__} {value!r}", source
    )


def _merge(base: dict[str, Any], update: Mapping[str, Any], source: str, prefix: str = "") -> None:
    for key, value in update.items():
        name = f"{prefix}{key}"
        if key not in base:
            known = ", ".join(sorted(base))
            raise MgslamError(f"unknown key {name!r} (known: {known})", source)
        if isinstance(base[key], dict):
            if not isinstance(value, dict):
                raise MgslamError(f"{name} must be a section", source)
            _merge(base[key], value, source, f"{name}.")
        else:
            base[key] = _coerce(value, base[key], name, source)


def parse_override(text: str) -> dict[str, Any]:
    """``section.key=value`` as a nested dict; the value is parsed as YAML."""
    if "=" not in text:
        raise MgslamError(f"override {text!r} is not KEY=VALUE", "--set")
    key, raw = text.split("=", 1)
    try:
        value = yaml.safe_load(raw) if raw.strip() else ""
    except yaml.YAMLError:
        value = raw
    nested: dict[str, Any] = {}
    node = nested
    parts = key.strip().split(".")
    for part in parts[:-1]:
        node = node.setdefault(part, {})
    node[parts[-1]] = value
    return nested


def load_config(
    preset: str | None = None,
    files: Iterable[str | Path] = (),
    overrides: Iterable[Mapping[str, Any] | str] = (),
) -> Config:
    """Defaults, then the dataset ``preset``, then user ``files``, then ``overrides``."""
    default_path = CONFIG_DIR / "default.yaml"
    config = _load_yaml(default_path)
    layers: list[tuple[str, Mapping[str, Any]]] = []
    if preset and preset != "default":
        path = CONFIG_DIR / f"{preset}.yaml"
        if path.is_file():
            layers.append((str(path), _load_yaml(path)))
    for file in files:
        layers.append((str(file), _load_yaml(Path(file))))
    for override in overrides:
        if isinstance(override, str):
            layers.append(("--set " + override, parse_override(override)))
        else:
            layers.append(("command line", override))
    for source, layer in layers:
        _merge(config, layer, source)
    return Config(config)
