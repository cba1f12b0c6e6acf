"""No module over 500 lines and no function over 80 outside tests."""

from __future__ import annotations

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
FOLDERS = ("mgslam", "factors", "configs", "tools")
MODULE_LINES, FUNCTION_LINES = 500, 80


def _sources() -> list[Path]:
    return sorted(f for folder in FOLDERS for f in (ROOT / folder).rglob("*.py"))


def test_modules_are_short() -> None:
    long = {
        f.relative_to(ROOT).as_posix(): n
        for f in _sources()
        if (n := len(f.read_text().splitlines())) > MODULE_LINES
    }
    assert not long, f"modules over {MODULE_LINES} lines: {long}"


def test_functions_are_short() -> None:
    long = {}
    for file in _sources():
        for node in ast.walk(ast.parse(file.read_text())):
            if isinstance(node, ast.FunctionDef | ast.AsyncFunctionDef):
                lines = node.end_lineno - node.lineno + 1
                if lines > FUNCTION_LINES:
                    long[f"{file.relative_to(ROOT).as_posix()}::{node.name}"] = lines
    assert not long, f"functions over {FUNCTION_LINES} lines: {long}"
