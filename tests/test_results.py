"""Results on record: benchmark result files and the README and docs tables generated from
them."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import pytest

from mgslam.bench.record import make_record, read_record, table_markdown, write_record
from mgslam.bench.summary import format_table, summarize
from mgslam.errors import MgslamError

ROOT = Path(__file__).resolve().parents[1]
TOOLS = ROOT / "tools"


def _tool(name: str, monkeypatch: pytest.MonkeyPatch):
    """tools/NAME.py imported as a module."""
    monkeypatch.syspath_prepend(str(TOOLS))
    sys.modules.pop(name, None)
    return __import__(name)


def _trial(sequence: str, system: str, trial: int, **figures) -> dict:
    return {"sequence": sequence, "system": system, "trial": trial, "error": None} | figures


TRIALS = [
    _trial("room", "ours", 0, ate=0.02, time_s=10.0, fps=5.0, stages_ms={"flow": 30.0}),
    _trial("room", "ours-noloop", 0, ate=0.05, time_s=9.0, fps=6.0),
    _trial("room", "orb-vo", 0, ate=0.5, time_s=12.0, fps=8.0, registered=60, frames=60),
]


def test_every_record_in_docs_results_reads() -> None:
    for file in sorted((ROOT / "docs" / "results").glob("*.json")):
        record = read_record(file)
        assert record["commit"] and record["command"] and record["machine"]["cores"]


def test_readme_tables_match_their_records(monkeypatch: pytest.MonkeyPatch) -> None:
    tool = _tool("readme_tables", monkeypatch)
    assert tool.main(["--check"]) == 0, "run tools/readme_tables.py and commit the pages"


def test_every_page_and_record_is_covered(monkeypatch: pytest.MonkeyPatch) -> None:
    tool = _tool("readme_tables", monkeypatch)
    covered = {p.resolve() for p in tool.pages()}
    assert (ROOT / "README.md").resolve() in covered
    for page in (ROOT / "docs").rglob("*.md"):
        assert page.resolve() in covered, f"{page} is not checked"
    # the results page shows every record on file, the README a summary of some
    results_page = (ROOT / "docs" / "results.md").read_text()
    named = " ".join(m.group(2) for m in tool.BLOCK.finditer(results_page))
    for record in sorted((ROOT / "docs" / "results").glob("*.json")):
        assert f"docs/results/{record.name}" in named, f"{record.name} has no table"
    assert tool.BLOCK.search((ROOT / "README.md").read_text()), "the README summary is generated"


def test_docs_page_block_with_chosen_columns(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    tool = _tool("readme_tables", monkeypatch)
    (tmp_path / "pyproject.toml").write_text("")
    columns = ["run", "ATE", "fps"]
    table = make_record("table", "mgslam run", ROOT, columns=columns, rows=[["x", 0.5, 9]])
    write_record(tmp_path / "docs" / "results" / "t.json", table)
    page = tmp_path / "docs" / "page.md"
    page.write_text(
        "# page\n<!-- results: docs/results/t.json | columns: fps; run -->\n<!-- /results -->\n"
    )
    assert [p.resolve() for p in tool.pages(tmp_path)] == [
        (tmp_path / "README.md").resolve(),
        page.resolve(),
    ]
    assert tool.main(["--file", str(page)]) == 0  # names resolve from the repository root
    assert "| fps | run |\n|---|---|\n| 9 | x |" in page.read_text()
    assert tool.main(["--file", str(page), "--check"]) == 0
    page.write_text(page.read_text().replace("columns: fps; run", "columns: speed"))
    assert tool.main(["--file", str(page)]) == 2  # no such column: one error line


def test_blocks_are_regenerated_and_the_rest_kept(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    tool = _tool("readme_tables", monkeypatch)
    bench = make_record("benchmark", "tools/benchmark.py --trials 1", ROOT, rows=summarize(TRIALS))
    write_record(tmp_path / "docs" / "results" / "a.json", bench)
    table = make_record("table", "mgslam run", ROOT, columns=["run", "ATE"], rows=[["x", None]])
    write_record(tmp_path / "docs" / "results" / "b.json", table)
    readme = tmp_path / "README.md"
    readme.write_text(
        "# title\nbefore\n<!-- results: docs/results/a.json -->\nstale\n<!-- /results -->\n"
        "between\n<!-- results: docs/results/b.json -->\n<!-- /results -->\nafter\n"
    )
    assert tool.main(["--readme", str(readme), "--check"]) == 1
    assert tool.main(["--readme", str(readme)]) == 0
    text = readme.read_text()
    assert text.startswith("# title\nbefore\n<!-- results: docs/results/a.json -->\n")
    assert format_table(bench["rows"]) in text and "stale" not in text
    assert "| run | ATE |\n|---|---|\n| x | - |" in text and text.endswith("after\n")
    assert "From `docs/results/a.json` (commit " in text
    assert tool.main(["--readme", str(readme), "--check"]) == 0
    (tmp_path / "docs" / "results" / "b.json").write_text("[]")
    assert tool.main(["--readme", str(readme)]) == 2  # one error line, the README untouched
    assert readme.read_text() == text


def test_tables_do_not_mix_kinds() -> None:
    bench = make_record("benchmark", "a", ROOT, rows=[])
    table = make_record("table", "b", ROOT, columns=["x"], rows=[])
    with pytest.raises(MgslamError, match="mix"):
        table_markdown([bench, table])
    with pytest.raises(MgslamError, match="unknown result kind"):
        make_record("guess", "c", ROOT)


def test_benchmark_tool_puts_its_result_on_record(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    tool = _tool("benchmark", monkeypatch)
    monkeypatch.setattr(tool, "run_benchmark", lambda cfg: list(TRIALS))
    out = tmp_path / "r.json"
    argv = ["--sequences", "loop-room", "--trials", "1", "--record", str(out), "--quiet"]
    assert tool.main(argv) == 0
    record = json.loads(out.read_text())
    assert record["kind"] == "benchmark"
    assert record["command"] == "tools/benchmark.py " + " ".join(argv)
    assert len(record["commit"]) == 40 and isinstance(record["dirty"], bool)
    assert record["machine"]["cores"] >= 1 and record["machine"]["python"]
    assert record["machine"]["cpu_id"].startswith("family ")
    assert record["machine"]["simd"] in ("avx512", "avx512 held to avx2", "avx2", "other")
    assert record["rows"] == summarize(TRIALS) and len(record["records"]) == 3
    assert record["settings"]["sequences"][0]["name"] == "loop-room"
    args = tool.parse_args(["--quick"])
    assert tool.record_path(args) is None
    assert tool.record_path(tool.parse_args([])).parent == ROOT / "docs" / "results"
