"""Configuration: YAML files in configs/ merged with user files and command-line overrides.

Every key must exist in ``configs/default.yaml``; values keep the default's type and stay in the
range their section's dataclass (``DataConfig``, ``FrontendConfig``, ...) declares, else the
layer that set them gets one error line (``frontend.patch_lifetime: 0 must be >= 1``).
``Config.typed()`` gives the merged configuration as those dataclasses.

The YAML files live in the repository's top-level ``configs/`` folder, which pyproject.toml installs
as the package ``mgslam.configs`` (a wheel holds them under ``mgslam/configs/``).
"""

from __future__ import annotations

import copy
import dataclasses
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field
from importlib import resources
from importlib.resources.abc import Traversable
from pathlib import Path
from typing import Any

import yaml

from mgslam.device import DEVICES
from mgslam.errors import MgslamError


def _config_dir() -> Traversable:
    """Where the YAML files are: the ``mgslam.configs`` package data, else the checkout's folder.

    The fallback serves a source checkout on ``sys.path`` and an editable install made before
    pyproject.toml mapped ``configs/`` onto ``mgslam.configs``: neither can import it. A checkout
    (a git worktree, say) on ``sys.path`` beside an editable install of another checkout reads
    its own folder, not the other's.
    """
    local = Path(__file__).resolve().parents[1] / "configs"
    try:
        packaged = resources.files("mgslam.configs")
    except ModuleNotFoundError:
        return local
    if (
        isinstance(packaged, Path)
        and (local / "default.yaml").is_file()
        and packaged.resolve() != local.resolve()
    ):
        return local
    return packaged


CONFIG_DIR = _config_dir()
PRESETS = ("default", "tum", "euroc", "replica", "scannet", "kitti", "synthetic")


@dataclass(frozen=True)
class Check:
    """A value's allowed range: ``lo`` (excluded where ``strict``) to ``hi``, or ``choices``."""

    lo: float | None = None
    hi: float | None = None
    strict: bool = False
    choices: tuple[str, ...] = ()

    def problem(self, value: Any) -> str | None:
        """Why ``value`` is out of range, or None."""
        if self.choices and value not in self.choices:
            return f"{value!r} must be one of {', '.join(self.choices)}"
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            return None
        if self.lo is not None and (value <= self.lo if self.strict else value < self.lo):
            return f"{value:g} must be {'>' if self.strict else '>='} {self.lo:g}"
        if self.hi is not None and value > self.hi:
            return f"{value:g} must be <= {self.hi:g}"
        return None


def _f(**check: Any) -> Any:
    """A dataclass field whose value ``Check(**check)`` admits (no default: the YAML has it)."""
    return field(metadata={"check": Check(**check)})


POSITIVE = {"lo": 0.0, "strict": True}
FRACTION = {"lo": 0.0, "hi": 1.0}


@dataclass(frozen=True)
class DataConfig:
    """Input frames: the size they are resized to and which of them are read."""

    width: int = _f(lo=16)
    height: int = _f(lo=16)
    stride: int = _f(lo=1)
    max_frames: int = _f(lo=0)
    max_skipped: float = _f(**FRACTION)


@dataclass(frozen=True)
class FrontendConfig:
    """The patch graph and tracker."""

    patches_per_frame: int = _f(lo=1)
    optimization_window: int = _f(lo=1)
    patch_lifetime: int = _f(lo=1)
    reference_rate: float = _f(lo=0)
    backward_frames: int = _f(lo=0)
    keyframe_threshold: float = _f(lo=0)
    keyframe_rotation_weight: float = _f(**FRACTION)
    motion_damping: float = _f(**FRACTION)
    init_frames: int = _f(lo=2)
    init_min_parallax: float = _f(lo=0)
    iterations: int = _f(lo=1)
    relocalize_after: int = _f(lo=1)
    coarse_patches: int = _f(lo=4)
    min_pnp_inliers: int = _f(lo=4)
    sampler: str = _f(choices=("random", "render", "auto"))
    border: int = _f(lo=0)
    max_edge_rotation: float = _f(lo=0)
    nonkeyframe_iterations: int = _f(lo=0)


@dataclass(frozen=True)
class FlowConfig:
    """Patch flow: Lucas-Kanade's window and confidences, the learned head, or a checkpoint."""

    kind: str = _f(choices=("lk", "learned", "dpvo"))
    weights: str = field()
    head: str = field()  # learned: the shipped LK head's name, or 'patchnet'
    head_sigma: float = _f(**POSITIVE)
    head_2d: bool = field()
    lk_window: int = _f(lo=3)
    lk_levels: int = _f(lo=0)
    fb_threshold: float = _f(**POSITIVE)
    photo_threshold: float = _f(**POSITIVE)


@dataclass(frozen=True)
class BackendConfig:
    """The solver, its robust loss, relinearization thresholds and gauge priors."""

    kind: str = _f(choices=("isam2", "batch"))
    huber: float = _f(lo=0)
    relinearize_threshold: float = _f(lo=0)
    depth_relinearize_threshold: float = _f(lo=0)
    loop_relinearize_threshold: float = _f(lo=0)
    relinearize_skip: int = _f(lo=1)
    pose_prior_sigma: float = _f(**POSITIVE)
    scale_prior_sigma: float = _f(**POSITIVE)
    depth_prior_sigma: float = _f(**POSITIVE)


@dataclass(frozen=True)
class LoopConfig:
    """Loop closure: the descriptor, candidate thresholds and verification."""

    enabled: bool = field()
    descriptor: str = _f(choices=("clip", "gradient"))
    clip_model: str = field()
    clip_pretrained: str = field()
    tau_sim: float = _f(lo=-1.0, hi=1.0)
    tau_sim_fallback: float = _f(lo=-1.0, hi=1.0)
    tau_flow: float = _f(lo=0)
    r_recent: int = _f(lo=0)
    min_inliers: int = _f(lo=5)
    max_error: float = _f(**POSITIVE)
    max_candidates: int = _f(lo=1)
    cooldown: int = _f(lo=0)
    max_loops: int = _f(lo=1)
    remeasure_edges: int = _f(lo=0)
    remeasure_threshold: float = _f(lo=0)
    batch_size: int = _f(lo=1)
    iterations: int = _f(lo=1)


@dataclass(frozen=True)
class MappingConfig:
    """The Gaussian map: window training, losses, learning rates, seeding, render sampler."""

    enabled: bool = field()
    window: int = _f(lo=1)
    iterations: int = _f(lo=0)
    final_iterations: int = _f(lo=0)
    ssim_weight: float = _f(**FRACTION)
    scale_threshold: float = _f(**POSITIVE)
    scale_weight: float = _f(lo=0)
    prune_opacity: float = _f(**FRACTION)
    keyframe_overlap: float = _f(**FRACTION)
    keyframe_translation: float = _f(lo=0)
    exposure: str = _f(choices=("none", "image", "channel"))
    exposure_prior: float = _f(lo=0)
    lr_exposure: float = _f(lo=0)
    refine_poses: bool = field()
    pose_prior: float = _f(lo=0)
    lr_rotation: float = _f(lo=0)
    lr_translation: float = _f(lo=0)
    densify_every: int = _f(lo=0)
    densify_until: float = _f(**FRACTION)
    densify_grad: float = _f(**POSITIVE)
    clone_scale: float = _f(**POSITIVE)
    prune_scale: float = _f(**POSITIVE)
    max_gaussians: int = _f(lo=1)
    max_anisotropy: float = _f(lo=1)
    anisotropy_weight: float = _f(lo=0)
    lr_means: float = _f(lo=0)
    lr_quats: float = _f(lo=0)
    lr_scales: float = _f(lo=0)
    lr_opacity: float = _f(lo=0)
    lr_colours: float = _f(lo=0)
    train_downscale: int = _f(lo=1)
    final_seconds: float = _f(lo=0)
    final_downscale: int = _f(lo=1)
    final_fine_fraction: float = _f(**FRACTION)
    final_lr_start: float = _f(**POSITIVE)
    final_lr_end: float = _f(**POSITIVE)
    refine_lr_start: float = _f(**POSITIVE)
    refine_lr_end: float = _f(**POSITIVE)
    mode: str = _f(choices=("paper", "dense"))
    seed_stride: int = _f(lo=0)
    seed_downscale: int = _f(lo=1)
    seed_alpha: float = _f(**FRACTION)
    seed_error: float = _f(lo=0)
    seed_depth_ratio: float = _f(lo=0)
    sampler_cells_x: int = _f(lo=1)
    sampler_cells_y: int = _f(lo=1)
    sampler_radius: int = _f(lo=0)
    sampler_downscale: int = _f(lo=1)
    threads: int = _f(lo=0)
    final_threads: int = _f(lo=0)


@dataclass(frozen=True)
class RunConfig:
    """The run's seed, thread count (0: the libraries' defaults) and torch device."""

    seed: int = _f(lo=0)
    threads: int = _f(lo=0)
    device: str = _f(choices=DEVICES)


@dataclass(frozen=True)
class Settings:
    """The whole configuration, one dataclass per section."""

    data: DataConfig
    frontend: FrontendConfig
    flow: FlowConfig
    backend: BackendConfig
    loop: LoopConfig
    mapping: MappingConfig
    run: RunConfig


SECTIONS: dict[str, type] = {
    "data": DataConfig,
    "frontend": FrontendConfig,
    "flow": FlowConfig,
    "backend": BackendConfig,
    "loop": LoopConfig,
    "mapping": MappingConfig,
    "run": RunConfig,
}
CHECKS: dict[str, Check] = {
    f"{section}.{f.name}": f.metadata["check"]
    for section, cls in SECTIONS.items()
    for f in dataclasses.fields(cls)
    if "check" in f.metadata
}


def check_value(name: str, value: Any, source: str) -> None:
    """Raise the one-line error for ``name`` (``section.key``) where ``value`` is out of range."""
    check = CHECKS.get(name)
    problem = None if check is None else check.problem(value)
    if problem is not None:
        raise MgslamError(f"{name}: {problem}", source)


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

    def typed(self) -> Settings:
        """The configuration as one dataclass per section (every key of every section)."""
        sections = {}
        for name, cls in SECTIONS.items():
            values = copy.deepcopy(dict(self[name]))
            try:
                sections[name] = cls(**values)
            except TypeError as exc:  # a key of default.yaml that the dataclass lacks, or back
                msg = f"config section {name!r} does not fit {cls.__name__}: {exc}"
                raise MgslamError(msg) from None
        return Settings(**sections)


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
            check_value(name, base[key], source)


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
    for section, values in config.items():
        for key, value in values.items() if isinstance(values, dict) else ():
            check_value(f"{section}.{key}", value, str(default_path))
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
