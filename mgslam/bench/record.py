"""Results on record: a measurement as a JSON file with the machine, commit and command behind it.

A record (``docs/results/NAME.json`` in the repository) holds ``kind`` (``benchmark``: summary
``rows`` as ``mgslam.bench.summary.summarize`` makes them, with the trials in ``records``;
``table``: ready ``columns`` and ``rows`` of cells), ``command``, ``commit`` (and ``dirty``:
uncommitted changes in the tracked files), ``date`` (UTC) and ``machine``. ``table_markdown``
renders one or more records as the markdown table tools/readme_tables.py puts in the README;
``write_table_record`` is how the tools put a ``table`` on record.
"""

from __future__ import annotations

import datetime as dt
import json
import os
import platform
import subprocess
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from mgslam.atomic import write_json
from mgslam.bench.summary import format_table
from mgslam.errors import MgslamError
from mgslam.simd import simd_level

KINDS = ("benchmark", "table")


def machine_info() -> dict[str, Any]:
    """The CPU (name, family and model, the SIMD level the libraries run at), core count, load
    (1, 5, 15 min), memory, OS and Python of this machine.

    Trajectories are repeatable on one kind of CPU only: held to AVX2, an AMD family 26 CPU
    still tracks kitti_clip1 (seed 0) to 2.41 cm where the AVX2 CPUs of the records gave 3.06.
    """
    cpu = platform.processor() or platform.machine()
    ids: dict[str, str] = {}
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            key, _, value = line.partition(":")
            key = key.strip()
            if key in ("model name", "cpu family", "model") and key not in ids:
                ids[key] = value.strip()
            if len(ids) == 3:
                break
    except OSError:
        pass
    cpu = ids.get("model name", cpu)
    memory_gib = None
    try:
        pages, size = os.sysconf("SC_PHYS_PAGES"), os.sysconf("SC_PAGE_SIZE")
        memory_gib = round(pages * size / 2**30, 1)
    except (ValueError, OSError, AttributeError):
        pass
    try:  # other work on the machine slows every speed figure
        load = [round(v, 2) for v in os.getloadavg()]
    except (OSError, AttributeError):
        load = None
    return {
        "cpu": cpu,
        "cpu_id": f"family {ids.get('cpu family', '?')} model {ids.get('model', '?')}",
        "simd": simd_level(),
        "cores": os.cpu_count(),
        "load_average": load,
        "memory_gib": memory_gib,
        "system": f"{platform.system()} {platform.release()}",
        "python": platform.python_version(),
    }


def git_state(folder: str | Path) -> tuple[str | None, bool]:
    """The commit checked out in ``folder`` and whether tracked files differ from it."""

    def git(*args: str) -> str | None:
        try:
            out = subprocess.run(
                ["git", *args], cwd=folder, capture_output=True, text=True, timeout=30
            )
        except (OSError, subprocess.SubprocessError):
            return None
        return out.stdout.strip() if out.returncode == 0 else None

    commit = git("rev-parse", "HEAD")
    status = git("status", "--porcelain", "--untracked-files=no")
    return commit, bool(status)


def make_record(kind: str, command: str, repo: str | Path, **content: Any) -> dict[str, Any]:
    """A record of ``kind`` made now on this machine from the checkout at ``repo``."""
    if kind not in KINDS:
        raise MgslamError(f"unknown result kind {kind!r} (known: {', '.join(KINDS)})")
    commit, dirty = git_state(repo)
    return {
        "kind": kind,
        "command": command,
        "commit": commit,
        "dirty": dirty,
        "date": dt.datetime.now(dt.UTC).strftime("%Y-%m-%dT%H:%M:%SZ"),
        "machine": machine_info(),
        **content,
    }


def write_record(path: str | Path, record: dict[str, Any]) -> Path:
    """Write ``record`` as JSON (atomically) and return its path."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    write_json(path, record)
    return path


def write_table_record(
    path: str | Path,
    command: str,
    repo: str | Path,
    columns: Sequence[str],
    rows: Sequence[Sequence[Any]],
    **content: Any,
) -> Path:
    """Put a ``table`` record of ``command`` (run in the checkout ``repo``) in ``path``."""
    record = make_record("table", command, repo, columns=list(columns), rows=rows, **content)
    return write_record(path, record)


def read_record(path: str | Path) -> dict[str, Any]:
    """A record file, checked for the fields every record has."""
    path = Path(path)
    try:
        record = json.loads(path.read_text())
    except FileNotFoundError:
        raise MgslamError("no such result file", path) from None
    except (OSError, json.JSONDecodeError) as exc:
        raise MgslamError(f"result file does not read: {exc}", path) from None
    if not isinstance(record, dict):
        raise MgslamError("not a result record (not a JSON object)", path)
    missing = [k for k in ("kind", "command", "commit", "date", "machine") if k not in record]
    if missing:
        raise MgslamError(f"not a result record (missing {', '.join(missing)})", path)
    if record["kind"] not in KINDS:
        raise MgslamError(f"unknown result kind {record['kind']!r}", path)
    return record


def _cell(value: Any) -> str:
    return "-" if value is None else str(value)


def table_markdown(records: Sequence[dict[str, Any]]) -> str:
    """One markdown table of the records' rows, in order (all of one kind; tables: one header)."""
    kinds = {r["kind"] for r in records}
    if len(kinds) != 1:
        raise MgslamError(f"one table cannot mix result kinds {sorted(kinds)}")
    if kinds == {"benchmark"}:
        return format_table([row for r in records for row in r["rows"]])
    columns = records[0]["columns"]
    if any(r["columns"] != columns for r in records):
        raise MgslamError("the records of one table must have the same columns")
    return markdown_table(columns, [row for r in records for row in r["rows"]])


def markdown_table(columns: Sequence[str], rows: Sequence[Sequence[Any]]) -> str:
    """A markdown table of ``rows`` of cells under ``columns`` (None shows as '-')."""
    lines = ["| " + " | ".join(columns) + " |", "|" + "---|" * len(columns)]
    lines += ["| " + " | ".join(_cell(c) for c in row) + " |" for row in rows]
    return "\n".join(lines)


def provenance(records: Sequence[dict[str, Any]], names: Sequence[str]) -> str:
    """One line naming each record's file, commit, date and machine."""
    parts = []
    for name, r in zip(names, records, strict=True):
        commit = (r.get("commit") or "unknown")[:10] + (" + changes" if r.get("dirty") else "")
        machine = r.get("machine") or {}
        where = f"{machine.get('cores', '?')}-core {machine.get('cpu', 'unknown CPU')}"
        if machine.get("cpu_id"):
            where += f" ({machine['cpu_id']}, {machine['simd']})"
        if machine.get("load_average"):
            where += f", load {machine['load_average'][0]:g}"
        parts.append(f"`{name}` (commit {commit}, {r['date'][:10]}, {where})")
    return "From " + "; ".join(parts) + "."
