"""The package's imports read top to bottom: no cycle, and no module imports a layer above its own.

Every import statement counts, also those inside functions and under ``TYPE_CHECKING``: a lazy
import still ties the two modules together.
"""

from __future__ import annotations

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
# checkout folder -> the package it is installed as (pyproject.toml package-dir)
SOURCES = {"mgslam": "mgslam", "configs": "mgslam.configs", "factors": "mgslam.factors"}

# bottom first; a module may import its own layer and the layers below it
LAYERS: list[tuple[str, ...]] = [
    (  # core types and services
        "mgslam",
        "mgslam.simd",
        "mgslam.errors",
        "mgslam.atomic",
        "mgslam.locks",
        "mgslam.runfolder",
        "mgslam.interrupts",
        "mgslam.geometry",
        "mgslam.camera",
        "mgslam.trajectory",
        "mgslam.config",
        "mgslam.configs",
        "mgslam.device",
    ),
    ("mgslam.data",),  # readers and file parsers
    ("mgslam.eval",),  # association, alignment, metrics, plots
    ("mgslam.factors",),
    ("mgslam.backend",),
    ("mgslam.frontend",),
    ("mgslam.mapping",),
    ("mgslam.loop",),
    ("mgslam.pipeline",),  # parts built from config sections
    ("mgslam.slam", "mgslam.run_summary"),
    ("mgslam.inspect",),  # run folders: factor graph, views
    ("mgslam.export",),
    ("mgslam.bench",),  # benchmark harness and peers
    ("mgslam.cli", "mgslam.__main__"),
]


def _modules() -> dict[str, Path]:
    """Dotted module name (as installed) -> source file, for every module of the package."""
    modules = {}
    for folder, package in SOURCES.items():
        for file in (ROOT / folder).rglob("*.py"):
            parts = list(file.relative_to(ROOT / folder).with_suffix("").parts)
            if parts[-1] == "__init__":
                parts = parts[:-1]
            modules[".".join([package, *parts])] = file
    return modules


def _known(name: str, modules: dict[str, Path]) -> str | None:
    """The longest prefix of ``name`` that is one of our modules."""
    while name and name not in modules:
        name = name.rpartition(".")[0]
    return name or None


def _imports(module: str, file: Path, modules: dict[str, Path]) -> set[str]:
    """Our modules that ``module`` imports anywhere in its source."""
    is_package = file.name == "__init__.py"
    found: set[str] = set()
    for node in ast.walk(ast.parse(file.read_text(), str(file))):
        names: list[str] = []
        if isinstance(node, ast.Import):
            names = [alias.name for alias in node.names]
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                anchor = module.split(".")[: len(module.split(".")) - node.level + is_package]
                base = ".".join([*anchor, base] if base else anchor)
            # ``from package import module`` names the module, else the package itself
            names = [
                f"{base}.{a.name}" if f"{base}.{a.name}" in modules else base for a in node.names
            ]
        for name in names:
            target = _known(name, modules)
            if target is not None and target != module:
                found.add(target)
    return found


def _graph() -> dict[str, set[str]]:
    modules = _modules()
    return {m: _imports(m, f, modules) for m, f in modules.items()}


def _layer(module: str) -> int | None:
    """Index in LAYERS of the most specific entry that holds ``module``."""
    best, best_len = None, -1
    for index, entries in enumerate(LAYERS):
        for entry in entries:
            holds = module == entry or (entry != "mgslam" and module.startswith(entry + "."))
            if holds and len(entry) > best_len:
                best, best_len = index, len(entry)
    return best


def _cycle(graph: dict[str, set[str]]) -> list[str] | None:
    """One import cycle as a path of modules, or None."""
    state: dict[str, int] = {}  # 1: on the current path, 2: done
    path: list[str] = []

    def visit(node: str) -> list[str] | None:
        state[node] = 1
        path.append(node)
        for nxt in sorted(graph.get(node, ())):
            if state.get(nxt) == 1:
                return path[path.index(nxt) :] + [nxt]
            if nxt not in state and (found := visit(nxt)) is not None:
                return found
        path.pop()
        state[node] = 2
        return None

    for start in sorted(graph):
        if start not in state and (found := visit(start)) is not None:
            return found
    return None


def test_every_module_has_a_layer() -> None:
    missing = sorted(m for m in _modules() if _layer(m) is None)
    assert not missing, f"modules in no layer of tests/test_layers.py LAYERS: {missing}"


def test_no_import_cycle() -> None:
    cycle = _cycle(_graph())
    assert cycle is None, "import cycle: " + " -> ".join(cycle or [])


def test_no_upward_import() -> None:
    upward = []
    for module, targets in sorted(_graph().items()):
        for target in sorted(targets):
            here, there = _layer(module), _layer(target)
            if here is not None and there is not None and there > here:
                upward.append(f"{module} -> {target}")
    assert not upward, "imports of a higher layer: " + ", ".join(upward)


def test_the_checks_see_cycles_and_layers() -> None:
    assert _cycle({"a": {"b"}, "b": {"c"}, "c": {"a"}}) == ["a", "b", "c", "a"]
    assert _cycle({"a": {"b"}, "b": set()}) is None
    assert _layer("mgslam.frontend.patchnet.network") == _layer("mgslam.frontend")
    assert _layer("mgslam.slam") > _layer("mgslam.frontend") > _layer("mgslam.trajectory")
    graph = _graph()
    assert "mgslam.factors.batches" in graph["mgslam.backend.solvers"]
    assert "mgslam.frontend.flow_types" in graph["mgslam.frontend.patchnet.learned_flow"]
