"""The typed configuration: a dataclass per section, range checks, one error line per bad value."""

from __future__ import annotations

import dataclasses
import subprocess
import sys
import typing
from pathlib import Path

import pytest
import yaml

from mgslam.cli.main import main
from mgslam.config import CONFIG_DIR, PRESETS, SECTIONS, Check, Settings, load_config
from mgslam.errors import MgslamError

DEFAULTS = yaml.safe_load((CONFIG_DIR / "default.yaml").read_text())


def test_dataclasses_cover_every_key_of_default_yaml() -> None:
    assert list(SECTIONS) == list(DEFAULTS) == [f.name for f in dataclasses.fields(Settings)]
    for section, cls in SECTIONS.items():
        fields = {f.name: f for f in dataclasses.fields(cls)}
        assert list(fields) == list(DEFAULTS[section]), f"{cls.__name__} vs default.yaml {section}"
        hints = typing.get_type_hints(cls)
        for key, value in DEFAULTS[section].items():
            want = hints[key]
            assert type(value) is want, f"{section}.{key}: {value!r} is not {want.__name__}"


@pytest.mark.parametrize("preset", PRESETS)
def test_every_preset_is_in_range_and_typed(preset: str) -> None:
    settings = load_config(preset).typed()
    assert settings.data.width >= 16 and settings.frontend.patch_lifetime >= 1
    typed, merged = dataclasses.asdict(settings), load_config(preset).to_dict()
    assert {k: {n: typed[k][n] for n in merged[k]} for k in merged} == merged


def test_check_messages() -> None:
    assert Check(lo=1).problem(0) == "0 must be >= 1"
    assert Check(lo=0, strict=True).problem(0.0) == "0 must be > 0"
    assert Check(lo=0, hi=1).problem(1.5) == "1.5 must be <= 1"
    assert Check(choices=("lk", "dpvo")).problem("sift") == "'sift' must be one of lk, dpvo"
    assert Check(lo=1).problem(1) is None and Check(lo=1).problem(True) is None


@pytest.mark.parametrize(
    ("override", "message"),
    [
        ("frontend.patch_lifetime=0", "frontend.patch_lifetime: 0 must be >= 1"),
        ("frontend.optimization_window=0", "frontend.optimization_window: 0 must be >= 1"),
        ("data.width=0", "data.width: 0 must be >= 16"),
        ("flow.lk_window=1", "flow.lk_window: 1 must be >= 3"),
        ("backend.pose_prior_sigma=0", "backend.pose_prior_sigma: 0 must be > 0"),
        ("flow.kind=sift", "flow.kind: 'sift' must be one of lk, learned, dpvo"),
    ],
)
def test_bad_values_on_the_command_line(
    override: str, message: str, capsys: pytest.CaptureFixture[str]
) -> None:
    status = main(["run", "--no-map", "--no-loop", "--max-frames", "2", "--set", override])
    err = capsys.readouterr().err
    assert status == 2
    assert err == f"mgslam run: error: --set {override}: {message}\n"


def test_bad_value_in_a_config_file_names_the_file(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    file = tmp_path / "mine.yaml"
    file.write_text("mapping:\n  ssim_weight: 2.0\n")
    assert main(["run", "--no-map", "--config", str(file)]) == 2
    err = capsys.readouterr().err
    assert err == f"mgslam run: error: {file}: mapping.ssim_weight: 2 must be <= 1\n"
    with pytest.raises(MgslamError, match=r"^command line: run.seed: -1 must be >= 0$"):
        load_config(overrides=[{"run": {"seed": -1}}])


def test_bad_value_exits_2_without_a_traceback(tmp_path: Path) -> None:
    cmd = [sys.executable, "-m", "mgslam", "run", "--set", "frontend.patch_lifetime=0"]
    out = subprocess.run(cmd, cwd=tmp_path, capture_output=True, text=True, timeout=120)
    assert out.returncode == 2
    assert out.stderr.splitlines() == [
        "mgslam run: error: --set frontend.patch_lifetime=0: "
        "frontend.patch_lifetime: 0 must be >= 1"
    ]
