"""The package's architecture as the tree shows it: no import cycles (lazy imports
inside functions count), no oversized modules, the public names in place."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

PACKAGE = Path(__file__).resolve().parent.parent / "mitsuba_trilinear"
ROOT = "mitsuba_trilinear"

#: Lines a module may have; the benchmarks and the float64 references are exempt
#: (long tables of cases and checks that read best in one place).
MAX_LINES = 600


def _modules() -> dict[str, Path]:
    out = {}
    for path in PACKAGE.rglob("*.py"):
        parts = path.relative_to(PACKAGE.parent).with_suffix("").parts
        if parts[-1] == "__init__":
            parts = parts[:-1]
        out[".".join(parts)] = path
    return out


def _is_package(name: str, modules: dict[str, Path]) -> bool:
    return modules[name].name == "__init__.py"


def _imports(name: str, modules: dict[str, Path]) -> set[str]:
    """Modules of the package that ``name`` imports anywhere in its code (also inside
    functions), resolved to the module a statement loads."""
    tree = ast.parse(modules[name].read_text())
    package = name if _is_package(name, modules) else name.rpartition(".")[0]
    found: set[str] = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            targets = [alias.name for alias in node.names]
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".")
                base = base[: len(base) - (node.level - 1)]
                origin = ".".join(base + ([node.module] if node.module else []))
            else:
                origin = node.module or ""
            # "from X import y": y is a submodule of X, or a name defined in X
            targets = [f"{origin}.{a.name}" if f"{origin}.{a.name}" in modules else origin for a in node.names]
        else:
            continue
        found.update(t for t in targets if t in modules and t != name)
    return found


def _cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """Strongly connected components with more than one module (Tarjan)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    out: list[list[str]] = []

    def visit(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        on_stack.add(v)
        for w in graph[v]:
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on_stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            component = []
            while True:
                w = stack.pop()
                on_stack.discard(w)
                component.append(w)
                if w == v:
                    break
            if len(component) > 1:
                out.append(sorted(component))

    for v in sorted(graph):
        if v not in index:
            visit(v)
    return out


def test_cycle_finder_finds_a_lazy_cycle():
    graph = {"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}
    assert _cycles(graph) == [["a", "b", "c"]]
    assert _cycles({"a": {"b"}, "b": set()}) == []


def test_import_resolution_sees_imports_inside_functions():
    modules = _modules()
    # plugins read named data sets through an import inside a function
    assert f"{ROOT}.data.scans" in _imports(f"{ROOT}.plugins.sources", modules)
    assert f"{ROOT}.grid.kernel" in _imports(f"{ROOT}.grid.isosurface", modules)


def test_no_import_cycles():
    modules = _modules()
    graph = {name: _imports(name, modules) for name in modules}
    cycles = _cycles(graph)
    assert not cycles, f"import cycles (lazy imports included): {cycles}"


def _size_checked(name: str) -> bool:
    return ".bench." not in name and not name.endswith(".reference")


@pytest.mark.parametrize("name", sorted(n for n in _modules() if _size_checked(n)))
def test_module_size(name):
    lines = len(_modules()[name].read_text().splitlines())
    assert lines <= MAX_LINES, f"{name}: {lines} lines (at most {MAX_LINES}); split it by job"


def test_public_names(mt):
    missing = [n for n in mt.__all__ if not hasattr(mt, n)]
    assert not missing
    for name in ("Isosurface", "TetIsosurface", "TetMesh", "load_tet_mesh", "from_scattered", "load_volume",
                 "iso_shapes", "load_dict", "render"):
        assert name in mt.__all__, name
