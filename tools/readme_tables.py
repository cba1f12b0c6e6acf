"""Regenerate the result tables of the README and the docs pages from the records in docs/results/.

    .venv/bin/python tools/readme_tables.py [--check] [--file PAGE ...]

Without ``--file`` every page is covered: README.md and each ``*.md`` under docs/. A table stands
between two marker comments that name its record files (paths relative to the repository root;
several files are merged into one table, rows in order), optionally followed by the columns to
keep, separated by semicolons:

    <!-- results: docs/results/a.json docs/results/b.json -->
    <!-- results: docs/results/a.json | columns: sequence; ATE median (min-max) -->
    ...generated table and a line naming the records...
    <!-- /results -->

Everything between the markers is rewritten; the rest of the page is left as it is. ``--check``
writes nothing and exits 1 when a table differs from its records (the test suite runs it).
"""

from __future__ import annotations

import argparse
import re
import sys
from pathlib import Path

from mgslam.bench.record import markdown_table, provenance, read_record, table_markdown
from mgslam.errors import MgslamError

ROOT = Path(__file__).resolve().parents[1]
# markers are whole lines (a marker quoted inside a sentence is no block)
BLOCK = re.compile(r"^(<!-- results: ([^>\n]*?) -->\n)(.*?)^(<!-- /results -->)$", re.S | re.M)
COLUMNS = " | columns: "


def pages(root: Path = ROOT) -> list[Path]:
    """The pages whose tables are generated: README.md and every docs page."""
    return [root / "README.md", *sorted((root / "docs").rglob("*.md"))]


def repository_root(page: Path) -> Path:
    """The folder record names are relative to: the nearest one above ``page`` that holds a
    pyproject.toml, else the page's own folder."""
    page = page.resolve()
    for folder in page.parents:
        if (folder / "pyproject.toml").is_file():
            return folder
    return page.parent


def select_columns(table: str, keep: list[str]) -> str:
    """The markdown ``table`` with only the columns named in ``keep``, in that order."""
    lines = table.splitlines()
    split = [[c.strip() for c in line.strip().strip("|").split("|")] for line in lines]
    header = split[0]
    missing = [name for name in keep if name not in header]
    if missing:
        raise MgslamError(f"no column {missing[0]!r} in the table (it has: {', '.join(header)})")
    index = [header.index(name) for name in keep]
    rows = [[row[i] or None for i in index] for row in split[2:]]
    return markdown_table(keep, rows)


def render(text: str, root: Path) -> str:
    """``text`` with every results block regenerated from the files it names under ``root``."""

    def block(match: re.Match[str]) -> str:
        spec, _, columns = match.group(2).partition(COLUMNS)
        names = spec.split()
        if not names:
            raise MgslamError("a results block names no record file")
        records = [read_record(root / name) for name in names]
        table = table_markdown(records)
        if columns:
            table = select_columns(table, [c.strip() for c in columns.split(";") if c.strip()])
        body = table + "\n\n" + provenance(records, names) + "\n"
        return match.group(1) + body + match.group(4)

    return BLOCK.sub(block, text)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(
        description=__doc__.splitlines()[0], formatter_class=argparse.ArgumentDefaultsHelpFormatter
    )
    p.add_argument(
        "--file",
        "--readme",
        dest="files",
        type=Path,
        action="append",
        help="a page to update (repeatable; default: README.md and every docs page)",
    )
    p.add_argument("--check", action="store_true", help="only report tables out of date")
    args = p.parse_args(argv)
    status = 0
    for page in args.files or pages():
        try:
            text = page.read_text()
            new = render(text, repository_root(page))
        except (MgslamError, OSError) as exc:
            print(f"readme_tables: {page}: error: {exc}", file=sys.stderr)
            return 2
        blocks = len(BLOCK.findall(text))
        if args.check:
            if new != text:
                print(f"readme_tables: {page} differs from its records; run {p.prog}")
                status = 1
            continue
        if new != text:
            page.write_text(new)
        done = "rewritten" if new != text else "unchanged"
        print(f"readme_tables: {page}: {blocks} table(s) {done}")
    if args.check and status == 0:
        print("readme_tables: every table up to date")
    return status


if __name__ == "__main__":
    sys.exit(main())
