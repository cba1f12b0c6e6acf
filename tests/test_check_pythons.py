"""tools/check_pythons.py: every Python that requires-python admits must resolve; torch is a
range for library users while constraints.txt pins the tested pair."""

from __future__ import annotations

import os
import sys
from pathlib import Path

import pytest
from packaging.requirements import Requirement

ROOT = Path(__file__).resolve().parents[1]


def _tool(monkeypatch: pytest.MonkeyPatch):
    monkeypatch.syspath_prepend(str(ROOT / "tools"))
    sys.modules.pop("check_pythons", None)
    import check_pythons

    return check_pythons


def test_pyproject_admits_312_and_takes_torch_as_a_range(monkeypatch: pytest.MonkeyPatch) -> None:
    tool = _tool(monkeypatch)
    admitted, requirements = tool.project_requirements(ROOT / "pyproject.toml", [])
    assert admitted.contains("3.11.0") and admitted.contains("3.12.0")
    by_name = {Requirement(r).name: Requirement(r) for r in requirements}
    for name in ("torch", "torchvision"):
        specs = list(by_name[name].specifier)
        assert specs and all(s.operator not in ("==", "===") for s in specs), f"{name} is pinned"
    pins = (ROOT / "constraints.txt").read_text().splitlines()
    assert any(line.startswith("torch==") for line in pins), "the tested torch stays pinned"


def test_an_admitted_python_that_does_not_resolve_fails(
    monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    tool = _tool(monkeypatch)
    asked = []

    def fake(python: str, requirements: list[str]):
        asked.append(python)
        if python == "3.12":
            return None, "ERROR: No matching distribution found for gtsam"
        return {"torch": "2.14.1"}, ""

    monkeypatch.setattr(tool, "resolve", fake)
    assert tool.main(["--pythons", "3.10", "3.11", "3.12"]) == 1
    out = capsys.readouterr().out
    assert "Python 3.12 (admitted): does not resolve" in out and "admits 3.12" in out
    assert "3.10 (not admitted): resolves, though" in out and asked == ["3.10", "3.11", "3.12"]
    assert tool.main(["--pythons", "3.11", "3.13", "--extras", "test"]) == 0
    with pytest.raises(SystemExit):
        tool.main(["--extras", "no-such-extra"])


@pytest.mark.network
@pytest.mark.skipif(
    os.environ.get("MGSLAM_NETWORK_TEST") != "1", reason="asks the package index; set it to 1"
)
def test_the_running_python_resolves(monkeypatch: pytest.MonkeyPatch) -> None:
    tool = _tool(monkeypatch)
    python = f"{sys.version_info.major}.{sys.version_info.minor}"
    assert tool.main(["--pythons", python]) == 0
