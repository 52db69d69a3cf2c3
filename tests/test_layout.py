"""The package's layering: no module imports another at load time that imports it back.

Only module-level imports count (an import inside a function runs later, when both modules
exist); a cycle among them makes import order matter and is where layers leak. The model
layer is held to more: no cycle even counting the imports inside functions. And no module
grows past :data:`MAX_LINES` without a stated reason (:data:`LONG_MODULES`).
"""

from __future__ import annotations

import ast
from pathlib import Path

import facefit

PACKAGE = Path(facefit.__file__).parent

#: Longest module (lines) before it has to say why it is one module.
MAX_LINES = 500
#: Modules allowed past MAX_LINES, each with its reason (path relative to src/facefit).
#: An entry goes when its module is split or shrinks below the limit; the test below
#: fails on entries that no longer need to be here.
LONG_MODULES: dict[str, str] = {}


def package_modules() -> dict[str, Path]:
    """``{dotted module name: source file}`` of every module in the package."""
    modules = {}
    for path in PACKAGE.rglob("*.py"):
        parts = ("facefit", *path.relative_to(PACKAGE).with_suffix("").parts)
        modules[".".join(parts[:-1] if parts[-1] == "__init__" else parts)] = path
    return modules


def _import_nodes(tree: ast.Module, inside_functions: bool):
    """The import statements of a module: its top level only, or every one (but not those
    under ``if TYPE_CHECKING:``, which never run)."""
    if not inside_functions:
        yield from tree.body
        return
    stack = list(tree.body)
    while stack:
        node = stack.pop()
        if isinstance(node, ast.If) and "TYPE_CHECKING" in ast.unparse(node.test):
            continue
        yield node
        stack.extend(ast.iter_child_nodes(node))


def module_graph(*, inside_functions: bool = False) -> dict[str, set[str]]:
    """``{module: modules of facefit it imports}``, at module level or also inside
    functions. A module's own parent packages are left out: they are always imported
    before it, so importing from them never makes a cycle."""
    modules = package_modules()
    graph = {}
    for name, path in modules.items():
        deps = set()
        for node in _import_nodes(ast.parse(path.read_text(encoding="utf-8")),
                                  inside_functions):
            if isinstance(node, ast.ImportFrom) and (node.module or "").startswith("facefit"):
                deps.add(node.module)
                deps.update(f"{node.module}.{a.name}" for a in node.names)
            elif isinstance(node, ast.Import):
                deps.update(a.name for a in node.names if a.name.startswith("facefit"))
        graph[name] = {d for d in deps
                       if d in modules and d != name and not name.startswith(d + ".")}
    return graph


def find_cycle(graph: dict[str, set[str]]) -> list[str] | None:
    """One import cycle as a list of modules, or None (iterative depth-first search)."""
    state: dict[str, int] = {}            # 1: on the current path, 2: finished
    for start in graph:
        if state.get(start):
            continue
        path, stack = [start], [iter(sorted(graph[start]))]
        state[start] = 1
        while stack:
            nxt = next(stack[-1], None)
            if nxt is None:
                state[path.pop()] = 2
                stack.pop()
            elif state.get(nxt) == 1:
                return [*path[path.index(nxt):], nxt]
            elif not state.get(nxt):
                state[nxt] = 1
                path.append(nxt)
                stack.append(iter(sorted(graph[nxt])))
    return None


def test_the_cycle_finder_finds_a_cycle():
    assert find_cycle({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": set()}) == ["a", "b", "c", "a"]
    assert find_cycle({"a": {"b"}, "b": set()}) is None


def test_no_import_cycle_inside_the_package():
    graph = module_graph()
    assert "facefit.fitting.personalize" in graph and len(graph) > 40
    assert find_cycle(graph) is None, find_cycle(graph)


def test_no_import_cycle_in_the_model_layer_even_inside_functions():
    """``FaceModel.save`` uses the native format, which rebuilds models by their class tag
    without importing the model classes: no lazy import runs back either."""
    graph = module_graph(inside_functions=True)
    models = {name: {d for d in deps if d.startswith("facefit.models")}
              for name, deps in graph.items() if name.startswith("facefit.models")}
    assert "facefit.models.native" in models["facefit.models.base"]
    assert find_cycle(models) is None, find_cycle(models)


def module_lines() -> dict[str, int]:
    """``{path relative to the package: number of lines}`` of every module."""
    return {path.relative_to(PACKAGE).as_posix(): len(path.read_text(encoding="utf-8")
                                                      .splitlines())
            for path in PACKAGE.rglob("*.py")}


def test_no_module_is_over_the_line_limit_without_a_reason():
    lines = module_lines()
    assert "models/base.py" in lines and len(lines) > 40
    unexplained = {name: n for name, n in sorted(lines.items())
                   if n > MAX_LINES and not LONG_MODULES.get(name, "").strip()}
    assert not unexplained, (f"modules over {MAX_LINES} lines (split them, or add them to "
                             f"LONG_MODULES with the reason): {unexplained}")


def test_every_long_module_entry_is_still_needed():
    lines = module_lines()
    stale = {name: lines.get(name) for name in LONG_MODULES
             if lines.get(name, 0) <= MAX_LINES}
    assert not stale, f"LONG_MODULES entries of modules not over {MAX_LINES} lines: {stale}"
