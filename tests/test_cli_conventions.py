"""Conventions every ``mgslam`` subcommand keeps: defaults in the help, ``--json FILE`` (``-``:
stdout), outputs named by ``--out``, ``--quiet`` and ``--overwrite`` where a command writes, the
run folder as the first positional argument of every command that reads one."""

from __future__ import annotations

import argparse
import json
import shutil
from pathlib import Path

import pytest

from mgslam.cli.arguments import HelpFormatter
from mgslam.cli.main import SUBCOMMANDS, build_parser, main

# options that name a file or folder the command writes
OUTPUT_OPTIONS = ("--out", "--json", "--plot", "--sheet", "--times")
# commands whose first positional argument is a run folder
READS_A_RUN = ("eval", "eval-map", "map", "render", "query", "view", "export", "graph")


def _subparsers(parser: argparse.ArgumentParser) -> dict[str, argparse.ArgumentParser]:
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            return dict(action.choices)
    return {}


def _leaves(parser: argparse.ArgumentParser, prefix: tuple[str, ...] = ()):
    """(command words, parser) of every command and action that takes no further action."""
    children = _subparsers(parser)
    if not children:
        yield prefix, parser
    for name, child in children.items():
        yield from _leaves(child, (*prefix, name))


LEAVES = dict(_leaves(build_parser()))
IDS = [" ".join(words) for words in LEAVES]


def _options(parser: argparse.ArgumentParser) -> dict[str, argparse.Action]:
    return {s: a for a in parser._actions for s in a.option_strings}


def test_every_subcommand_is_walked() -> None:
    assert {words[0] for words in LEAVES} == set(SUBCOMMANDS)
    assert len(LEAVES) >= len(SUBCOMMANDS) + 6 + 5 - 2  # graph's six actions, export's five


@pytest.mark.parametrize("words", LEAVES, ids=IDS)
def test_help_shows_every_default(words: tuple[str, ...]) -> None:
    parser = LEAVES[words]
    assert parser.formatter_class is HelpFormatter
    text = " ".join(parser.format_help().split())
    for action in parser._actions:
        if action.default in (None, False, [], argparse.SUPPRESS) or action.help is None:
            continue
        assert str(action.default) in text, f"{' '.join(words)}: default of {action.dest}"


@pytest.mark.parametrize("words", LEAVES, ids=IDS)
def test_output_conventions(words: tuple[str, ...]) -> None:
    parser = LEAVES[words]
    options = _options(parser)
    positionals = [a for a in parser._actions if not a.option_strings]
    assert all(a.dest != "out" for a in positionals), "outputs are named by --out"
    if "--json" in options:
        assert options["--json"].metavar == "FILE" and options["--json"].nargs is None
        assert "'-'" in options["--json"].help
    if any(o in options for o in OUTPUT_OPTIONS):
        assert "--quiet" in options and "--overwrite" in options, "a writer lacks them"
    if words[0] in READS_A_RUN:
        assert positionals[0].metavar == "RUN", "the run folder comes first"


def test_graph_help_lists_all_six_actions() -> None:
    text = _subparsers(build_parser())["graph"].format_help()
    for action in ("summary", "dot", "plot", "residuals", "flow-errors", "headings"):
        assert action in text


def _run_with_ground_truth(tmp_path: Path) -> Path:
    """A run folder whose summary.json names a synthetic TUM sequence with ground truth, its
    trajectory.tum that ground truth itself."""
    seq = tmp_path / "seq"
    argv = ["synth", "--out", str(seq), "--frames", "6", "--width", "32", "--height", "24"]
    assert main([*argv, "--quiet"]) == 0
    run = tmp_path / "run"
    run.mkdir()
    shutil.copy(seq / "groundtruth.txt", run / "trajectory.tum")
    source = {"path": str(seq), "kind": "tum", "width": 32, "height": 24}
    (run / "summary.json").write_text(json.dumps({"input": source}))
    return run


def test_eval_reads_a_run_folder_and_json_goes_where_asked(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    run = _run_with_ground_truth(tmp_path)
    capsys.readouterr()
    assert main(["eval", str(run), "--json", "-"]) == 0
    figures = json.loads(capsys.readouterr().out)  # stdout holds the JSON alone
    assert figures["matched"] == 6 and figures["ate.rmse"] < 1e-6
    out = tmp_path / "ate.json"
    assert main(["eval", str(run), "--json", str(out), "--quiet"]) == 0
    assert json.loads(out.read_text())["matched"] == 6
    assert "wrote" not in capsys.readouterr().out
    assert main(["eval", str(run), "--json", str(out)]) == 2  # refused: it exists
    assert "--overwrite" in capsys.readouterr().err
    assert main(["eval", str(run), "--json", str(out), "--overwrite"]) == 0
    assert main(["eval", "--est", str(run / "trajectory.tum")]) == 2  # no ground truth named
    (run / "summary.json").write_text("{}")
    assert main(["eval", str(run)]) == 2
    assert "pass --gt FILE" in capsys.readouterr().err
