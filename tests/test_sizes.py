"""No module over 500 lines and no function over 80 outside tests, but for the few named below
that are still to be split (each is a known debt: new code keeps to the limits)."""

from __future__ import annotations

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
FOLDERS = ("mgslam", "factors", "configs", "tools")
MODULE_LINES, FUNCTION_LINES = 500, 80
# still to be split (the tracker into initializer, locator, keyframe policy and orchestrator)
LONG_MODULES = {"mgslam/frontend/tracker.py", "mgslam/backend/solvers.py"}
LONG_FUNCTIONS = {
    "mgslam/frontend/tracker.py::_two_view_init",
    "mgslam/frontend/tracker.py::_track",
    "tools/bench_patchnet.py::main",
}


def _sources() -> list[Path]:
    return sorted(f for folder in FOLDERS for f in (ROOT / folder).rglob("*.py"))


def test_modules_are_short() -> None:
    long = {
        f.relative_to(ROOT).as_posix(): n
        for f in _sources()
        if (n := len(f.read_text().splitlines())) > MODULE_LINES
    }
    new = {name: n for name, n in long.items() if name not in LONG_MODULES}
    assert not new, f"modules over {MODULE_LINES} lines: {new}"


def test_functions_are_short() -> None:
    long = {}
    for file in _sources():
        for node in ast.walk(ast.parse(file.read_text())):
            if isinstance(node, ast.FunctionDef | ast.AsyncFunctionDef):
                lines = node.end_lineno - node.lineno + 1
                if lines > FUNCTION_LINES:
                    long[f"{file.relative_to(ROOT).as_posix()}::{node.name}"] = lines
    new = {name: n for name, n in long.items() if name not in LONG_FUNCTIONS}
    assert not new, f"functions over {FUNCTION_LINES} lines: {new}"
