"""The package's import graph: no cycles (lazy imports inside functions counted), and no library module
imports the CLI's command modules."""

from __future__ import annotations

import ast
import graphlib
from pathlib import Path

import f3rm_drake
import f3rm_drake.systems

ROOTS = {"f3rm_drake": Path(f3rm_drake.__file__).parent, "f3rm_drake.systems": Path(f3rm_drake.systems.__file__).parent}


def _modules() -> dict[str, Path]:
    """Every module of the package by dotted name (``systems/`` is installed as ``f3rm_drake.systems``)."""
    out = {}
    for package, root in ROOTS.items():
        for path in root.rglob("*.py"):
            parts = list(path.relative_to(root).with_suffix("").parts)
            if package == "f3rm_drake" and parts[0] == "systems":
                continue
            out[".".join([package, *parts[:-1]] + ([] if parts[-1] == "__init__" else [parts[-1]]))] = path
    return out


def import_graph() -> dict[str, set[str]]:
    """Module -> the package's modules it imports anywhere in its source (top level or inside functions)."""
    modules, graph = _modules(), {}
    for name, path in modules.items():
        package = name if path.name == "__init__.py" else name.rpartition(".")[0]
        targets = set()
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.Import):
                targets.update(a.name for a in node.names)
            elif isinstance(node, ast.ImportFrom):
                base = node.module or ""
                if node.level:
                    base = ".".join(package.split(".")[:len(package.split(".")) - node.level + 1] + ([base] if base else []))
                targets.update(f"{base}.{a.name}" if f"{base}.{a.name}" in modules else base for a in node.names)
        resolved = set()
        for target in targets:
            while target and target not in modules:
                target = target.rpartition(".")[0]
            if target and target != name and not name.startswith(target + "."):  # a package's own __init__
                resolved.add(target)
        graph[name] = resolved
    return graph


def test_the_package_has_no_import_cycle():
    graph = import_graph()
    assert "f3rm_drake.systems.pipeline" in graph and "f3rm_drake.fields.components.encodings" in graph
    try:
        list(graphlib.TopologicalSorter(graph).static_order())
    except graphlib.CycleError as e:
        raise AssertionError(f"import cycle: {' -> '.join(e.args[1])}") from None


def test_a_cycle_is_found_where_there_is_one():
    graph = {**import_graph(), "f3rm_drake.io": {"f3rm_drake.config"}}  # config imports io (through fields)
    try:
        list(graphlib.TopologicalSorter(graph).static_order())
    except graphlib.CycleError:
        return
    raise AssertionError("the cycle io -> config -> ... -> io was not found")


def test_no_library_module_imports_a_command_module():
    offenders = {m: sorted(d for d in deps if d.startswith("f3rm_drake.commands"))
                 for m, deps in import_graph().items()
                 if not m.startswith("f3rm_drake.commands") and m != "f3rm_drake.cli"}
    assert not {m: d for m, d in offenders.items() if d}
