"""The README is for users and short; every page's links and pictures lead somewhere."""

from __future__ import annotations

import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
README = ROOT / "README.md"
PAGES = [README, *sorted((ROOT / "docs").rglob("*.md"))]
LINK = re.compile(r"!?\[[^\]]*\]\(([^)\s#]+)(?:#[^)]*)?\)")


# pictures made by a command of a run that lands separately (mgslam eval-map --sheet)
def test_readme_is_short_and_starts_with_the_commands() -> None:
    lines = README.read_text().splitlines()
    assert len(lines) <= 250
    head = lines[:40]
    assert any(line.startswith("![") for line in head), "a picture in the first screen"
    setup = [line for line in head if line.startswith("tools/setup.sh")]
    main = [line for line in head if line.startswith(".venv/bin/mgslam run")]
    assert setup and main and any("pytest" in line for line in head)
    # the main command runs the whole system: loop closure and mapping stay on
    assert "--no-loop" not in main[0] and "--no-map" not in main[0]


@pytest.mark.parametrize("page", PAGES, ids=[str(p.relative_to(ROOT)) for p in PAGES])
def test_links_and_pictures_exist(page: Path) -> None:
    text = page.read_text()
    for target in LINK.findall(text):
        if "://" in target or target.startswith("mailto:"):
            continue
        path = (page.parent / target).resolve()
        assert path.exists(), f"{page.name}: {target} does not exist"
    for banned in ("../shared/data", "the issue's"):
        assert banned not in text, f"{page.name} says {banned!r}"


def test_pictures_are_small() -> None:
    for picture in (ROOT / "docs" / "images").glob("*.png"):
        assert picture.stat().st_size < 200_000, f"{picture.name} is over 200 KB"
