"""The package's layers: each module imports only modules of lower layers or
of its own subpackage, and the import graph has no cycle (issue 13).

Layers, lowest first: errors, _version, _files, _accel (0) < physics (1) < solve,
scenario (2) < io (3) < studies, fitting (4) < cli (5). Function-level
imports count as much as module-level ones: a lazy import is still a
dependency.
"""

import ast
from pathlib import Path

import pytest

PACKAGE = Path(__file__).resolve().parent.parent / "jaxrail"
RANK = {"errors": 0, "_version": 0, "_files": 0, "_accel": 0, "physics": 1, "solve": 2, "scenario": 2, "io": 3}
RANK.update(studies=4, fitting=4, cli=5)


def _module_name(path: Path) -> str:
    parts = list(path.relative_to(PACKAGE.parent).with_suffix("").parts)
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def _imports(path: Path, modules) -> set[str]:
    """Every jaxrail module that `path` imports, anywhere in it (`from pkg
    import name` imports the module pkg.name where there is one, else pkg)."""
    here = _module_name(path).split(".")
    package = here if path.name == "__init__.py" else here[:-1]
    out = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            out.update(a.name for a in node.names)
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                base = ".".join(package[: len(package) - node.level + 1] + ([base] if base else []))
            for a in node.names:
                out.add(f"{base}.{a.name}" if f"{base}.{a.name}" in modules else base)
    return {m for m in out if m == "jaxrail" or m.startswith("jaxrail.")}


def _graph() -> dict[str, set[str]]:
    modules = {_module_name(p): p for p in PACKAGE.rglob("*.py")}
    return {name: {m for m in _imports(path, modules) if m in modules} for name, path in modules.items()}


def _layer(module: str) -> str | None:
    parts = module.split(".")
    return parts[1] if len(parts) > 1 else None


def upward_imports(graph) -> list[str]:
    bad = []
    for module, deps in graph.items():
        layer = _layer(module)
        if layer is None or module == "jaxrail.__main__":
            continue  # the top-level package re-exports the public names
        for dep in deps:
            other = _layer(dep)
            if other is None:
                bad.append(f"{module} imports the top-level package")
            elif other != layer and RANK[other] >= RANK[layer]:
                bad.append(f"{module} ({layer}, layer {RANK[layer]}) imports {dep} ({other}, layer {RANK[other]})")
    return sorted(bad)


def cycles(graph) -> list[list[str]]:
    """The import cycles among modules (each as a path that returns to its start)."""
    found, state = [], {}

    def visit(node, stack):
        state[node] = "open"
        stack.append(node)
        for dep in sorted(graph.get(node, ())):
            if dep == node or _is_package_of(dep, node):
                continue  # a module's own package __init__ is not a cycle of modules
            if state.get(dep) == "open":
                found.append(stack[stack.index(dep) :] + [dep])
            elif dep not in state:
                visit(dep, stack)
        stack.pop()
        state[node] = "done"

    for node in sorted(graph):
        if node not in state:
            visit(node, [])
    return found


def _is_package_of(package: str, module: str) -> bool:
    return module.startswith(package + ".")


def test_every_module_has_a_layer():
    for module in _graph():
        layer = _layer(module)
        assert layer is None or layer in RANK or module == "jaxrail.__main__", f"{module}: no layer"


def test_no_module_imports_a_layer_above_its_own():
    assert upward_imports(_graph()) == []


def test_the_import_graph_has_no_cycle():
    assert cycles(_graph()) == []


@pytest.mark.parametrize(
    "graph, upward, cyclic",
    [
        ({"jaxrail.physics.a": {"jaxrail.cli.b"}, "jaxrail.cli.b": set()}, 1, 0),
        ({"jaxrail.studies.a": {"jaxrail.fitting.b"}, "jaxrail.fitting.b": set()}, 1, 0),
        ({"jaxrail.physics.a": {"jaxrail.physics.b"}, "jaxrail.physics.b": {"jaxrail.physics.a"}}, 0, 1),
        ({"jaxrail.cli.a": {"jaxrail.physics.b"}, "jaxrail.physics.b": set()}, 0, 0),
        ({"jaxrail.io.a": {"jaxrail"}}, 1, 0),
    ],
)
def test_the_checks_catch_what_they_look_for(graph, upward, cyclic):
    """The checks can fail: an upward import, a sideways one between layers
    of one rank, a cycle and a reach to the top-level package are found."""
    assert len(upward_imports(graph)) == upward
    assert len(cycles(graph)) == cyclic
