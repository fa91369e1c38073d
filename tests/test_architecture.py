"""The project's shape, read from its source: the layers import one way and no
module imports itself back through others.

Every `import` and `from ... import` of a project module counts, also those
inside functions (a lazy import is still a dependency) and those under
TYPE_CHECKING (a cycle of types is still a cycle for a reader).
"""

from __future__ import annotations

import ast
import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("replay", "predictors", "detectors", "service")
# A package may import only the packages after it in this order.
LAYERS = ("service", "detectors", "predictors", "replay")


def _module_name(path: Path) -> str:
    parts = path.relative_to(ROOT).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def _modules() -> dict[str, Path]:
    return {
        _module_name(p): p for package in PACKAGES for p in sorted((ROOT / package).rglob("*.py"))
    }


def _imports(path: Path, modules: dict[str, Path]) -> set[str]:
    """The project modules `path` imports (a `from pkg import name` of a
    submodule counts as that submodule)."""
    found: set[str] = set()
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            names = [alias.name for alias in node.names]
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            names = [node.module] + [f"{node.module}.{alias.name}" for alias in node.names]
        else:
            continue
        for name in names:
            while name and name not in modules:
                name = name.rpartition(".")[0]
            if name and not name.endswith("__init__"):
                found.add(name)
    return found


def _graph() -> dict[str, set[str]]:
    modules = _modules()
    graph = {name: _imports(path, modules) for name, path in modules.items()}
    # A package's own __init__ is no dependency of its modules.
    return {
        name: {d for d in deps if not name.startswith(d + ".")} - {name}
        for name, deps in graph.items()
    }


def _cycle(graph: dict[str, set[str]]) -> list[str] | None:
    """One import cycle, as the list of modules around it, or None."""
    state: dict[str, int] = {}
    stack: list[str] = []

    def visit(node: str) -> list[str] | None:
        state[node] = 1
        stack.append(node)
        for dep in sorted(graph.get(node, ())):
            if state.get(dep) == 1:
                return stack[stack.index(dep) :] + [dep]
            if dep not in state:
                found = visit(dep)
                if found:
                    return found
        stack.pop()
        state[node] = 2
        return None

    for node in sorted(graph):
        if node not in state:
            found = visit(node)
            if found:
                return found
    return None


def test_the_source_tree_has_no_import_cycle() -> None:
    assert _cycle(_graph()) is None


def test_the_cycle_finder_finds_a_planted_cycle() -> None:
    graph = {"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}
    assert _cycle(graph) == ["a", "b", "c", "a"]


@pytest.mark.parametrize("package", LAYERS[1:])
def test_a_layer_imports_only_the_layers_below_it(package: str) -> None:
    below = set(LAYERS[LAYERS.index(package) + 1 :])
    offending = sorted(
        f"{module} -> {dep}"
        for module, deps in _graph().items()
        if module.split(".")[0] == package
        for dep in deps
        if dep.split(".")[0] not in below | {package}
    )
    assert offending == []


def test_library_modules_never_import_the_command_line() -> None:
    offending = sorted(
        f"{module} -> {dep}"
        for module, deps in _graph().items()
        if not module.startswith(("service.commands", "service.cli"))
        for dep in deps
        if dep.startswith(("service.commands", "service.cli"))
    )
    assert offending == []


def _layout_rows() -> dict[str, str]:
    """folder -> its row's text, from the README's layout table."""
    lines = (ROOT / "README.md").read_text().splitlines()
    start = lines.index("| folder | owns |")
    rows = {}
    for line in lines[start + 2 :]:
        if not line.startswith("|"):
            break
        folder, owns = (cell.strip() for cell in line.strip("|").split("|", 1))
        rows[folder.strip("`").rstrip("/")] = owns
    return rows


def test_the_readme_layout_table_names_every_package_and_only_what_exists() -> None:
    rows = _layout_rows()
    packages = {
        str(p.parent.relative_to(ROOT))
        for package in PACKAGES
        for p in (ROOT / package).rglob("__init__.py")
    }
    assert packages | {"tests"} == set(rows)
    for folder, owns in rows.items():
        for name in re.findall(r"`([\w/]+\.py)`", owns):
            path = ROOT / name if "/" in name else ROOT / folder / name
            assert path.is_file(), f"README layout: {folder}/ names {name}, which does not exist"
