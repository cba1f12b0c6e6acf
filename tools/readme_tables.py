"""Regenerate the README's result tables from the records in docs/results/.

    .venv/bin/python tools/readme_tables.py [--check] [--readme README.md]

A table stands between two marker comments that name its record files (paths relative to the
repository; several files are merged into one table, rows in order):

    <!-- results: docs/results/a.json docs/results/b.json -->
    ...generated table and a line naming the records...
    <!-- /results -->

Everything between the markers is rewritten; the rest of the README is left as it is. ``--check``
writes nothing and exits 1 when a table differs from its records (CI runs it via the tests).
"""

from __future__ import annotations

import argparse
import re
import sys
from pathlib import Path

from mgslam.bench.record import provenance, read_record, table_markdown
from mgslam.errors import MgslamError

ROOT = Path(__file__).resolve().parents[1]
# markers are whole lines (a marker quoted inside a sentence is no block)
BLOCK = re.compile(r"^(<!-- results: ([^>\n]*?) -->\n)(.*?)^(<!-- /results -->)$", re.S | re.M)


def render(text: str, root: Path) -> str:
    """``text`` with every results block regenerated from the files it names under ``root``."""

    def block(match: re.Match[str]) -> str:
        names = match.group(2).split()
        if not names:
            raise MgslamError("a results block names no record file")
        records = [read_record(root / name) for name in names]
        body = table_markdown(records) + "\n\n" + provenance(records, names) + "\n"
        return match.group(1) + body + match.group(4)

    return BLOCK.sub(block, text)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--readme", type=Path, default=ROOT / "README.md", help="the file to update")
    p.add_argument("--check", action="store_true", help="only report tables out of date")
    args = p.parse_args(argv)
    try:
        text = args.readme.read_text()
        new = render(text, args.readme.resolve().parent)
    except (MgslamError, OSError) as exc:
        print(f"readme_tables: error: {exc}", file=sys.stderr)
        return 2
    blocks = len(BLOCK.findall(text))
    if args.check:
        if new != text:
            print(f"readme_tables: {args.readme} differs from its records; run {p.prog}")
            return 1
        print(f"readme_tables: {blocks} table(s) up to date")
        return 0
    if new != text:
        args.readme.write_text(new)
    print(f"readme_tables: {blocks} table(s) {'rewritten' if new != text else 'unchanged'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
