"""The folder list is the architecture: imports point only down (game <- planning <- runs
<- evaluation <- analysis <- benchmarking <- cli) and never in a circle, read from the source
with ``ast`` (no module is imported)."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

PACKAGE = Path(__file__).resolve().parents[1] / "difftetris_cli"
LAYERS = ("game", "planning", "runs", "evaluation", "analysis", "benchmarking", "cli")
"""Bottom to top: a layer may import the layers before it, never those after it."""
TOP_LEVEL_ALLOWED = {"__init__.py", "__main__.py", "errors.py"}


def imported_modules(path: Path) -> set[str]:
    """Absolute dotted names of every ``difftetris_cli`` module ``path`` imports."""
    rel = path.relative_to(PACKAGE.parent).with_suffix("")
    parts = list(rel.parts)
    package = parts[:-1] if parts[-1] != "__init__" else parts[:-1]
    out: set[str] = set()
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            out.update(a.name for a in node.names if a.name.startswith("difftetris_cli"))
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package[: len(package) - node.level + 1]
                mod = ".".join(base + ([node.module] if node.module else []))
            else:
                mod = node.module or ""
            if not mod.startswith("difftetris_cli"):
                continue
            out.add(mod)
            out.update(f"{mod}.{a.name}" for a in node.names)  # `from . import engine`
    return out


def layer_of(module: str) -> str | None:
    parts = module.split(".")
    return parts[1] if len(parts) > 1 and parts[1] in LAYERS else None


SOURCES = sorted(p for layer in LAYERS for p in (PACKAGE / layer).rglob("*.py"))


def test_every_layer_is_a_package_and_the_top_holds_nothing_else():
    for layer in LAYERS:
        assert (PACKAGE / layer / "__init__.py").is_file(), layer
    top = {p.name for p in PACKAGE.glob("*.py")}
    assert top <= TOP_LEVEL_ALLOWED, top - TOP_LEVEL_ALLOWED
    assert len(SOURCES) > 20


@pytest.mark.parametrize("path", SOURCES, ids=lambda p: str(p.relative_to(PACKAGE)))
def test_imports_point_only_down(path):
    own = LAYERS.index(path.relative_to(PACKAGE).parts[0])
    above = set(LAYERS[own + 1:])
    bad = sorted(m for m in imported_modules(path) if layer_of(m) in above)
    assert not bad, f"{path.relative_to(PACKAGE)} imports {bad} from a layer above it"


def test_the_import_reader_sees_relative_and_absolute_imports():
    """The checker itself: a planning module importing the CLI is caught either way."""
    probe = PACKAGE / "planning" / "_probe_for_test.py"
    probe.write_text("from ..cli import app\nimport difftetris_cli.runs.registry\n"
                     "from . import scoring\n")
    try:
        mods = imported_modules(probe)
    finally:
        probe.unlink()
    assert "difftetris_cli.cli" in mods and "difftetris_cli.runs.registry" in mods
    assert "difftetris_cli.planning.scoring" in mods
    assert {layer_of(m) for m in mods} >= {"cli", "runs", "planning"}


def module_name(path: Path) -> str:
    parts = list(path.relative_to(PACKAGE.parent).with_suffix("").parts)
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def import_graph() -> dict[str, set[str]]:
    """Module -> the package modules it imports (names that are not modules dropped)."""
    modules = {module_name(p): p for p in SOURCES}
    return {m: {i for i in imported_modules(p) if i in modules and i != m}
            for m, p in modules.items()}


def find_cycle(graph: dict[str, set[str]]) -> list[str] | None:
    """One import circle in ``graph`` (a list of modules, first == last), or None."""
    state: dict[str, int] = {}
    stack: list[str] = []

    def visit(m: str) -> list[str] | None:
        state[m] = 1
        stack.append(m)
        for n in sorted(graph.get(m, ())):
            if state.get(n) == 1:
                return stack[stack.index(n):] + [n]
            if n not in state and (found := visit(n)):
                return found
        stack.pop()
        state[m] = 2
        return None

    for m in sorted(graph):
        if m not in state and (found := visit(m)):
            return found
    return None


def test_no_import_circle_anywhere():
    """Inside a layer too: no module reaches itself through the package's imports (package
    ``__init__`` modules count as modules, as Python imports them)."""
    cycle = find_cycle(import_graph())
    assert cycle is None, " -> ".join(cycle)


def test_the_circle_finder_finds_a_circle():
    graph = {"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}
    assert find_cycle(graph) == ["a", "b", "c", "a"]
    assert find_cycle({"a": {"b"}, "b": set()}) is None


def test_method_code_raises_its_own_errors_not_the_clis():
    """``planning`` and ``game`` never raise the bare ``UserError``: each has its own type."""
    for layer in ("game", "planning"):
        for path in (PACKAGE / layer).rglob("*.py"):
            for node in ast.walk(ast.parse(path.read_text())):
                if isinstance(node, ast.Raise) and isinstance(node.exc, ast.Call):
                    func = node.exc.func
                    name = getattr(func, "id", getattr(func, "attr", None))
                    assert name != "UserError", f"{path.relative_to(PACKAGE)} raises UserError"
