"""No new import cycles among the modules of ``course_lib``.

A cycle makes a module's behaviour depend on which of its partners was imported first (a name
half-defined at import time), and it means two ideas cannot be read, tested or changed apart.
The walk reads the source with :mod:`ast`, so nothing is imported: module-level and function-level
imports both count (a function-level import runs too, only later), and so do those under
``if TYPE_CHECKING:`` (they never run, but the two modules still cannot be read apart).
``from course_lib.x import y`` is an edge to
``course_lib.x.y`` when that is a module, else to ``course_lib.x``; a package's ``__init__`` is the
package.
"""

from __future__ import annotations

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1] / "course_lib"  # read, not imported

# Cycles tolerated, each a set of modules that import one another (directly or through the others);
# a cycle found must lie inside one of these. None is left: every cycle is a failure.
KNOWN_CYCLES: list[set[str]] = []


def module_name(path: Path) -> str:
    parts = path.relative_to(ROOT.parent).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def all_modules() -> dict[str, Path]:
    return {module_name(path): path for path in ROOT.rglob("*.py")}


def imported(node: ast.Import | ast.ImportFrom, module: str, is_package: bool, modules: dict[str, Path]) -> set[str]:
    """The course_lib modules one import statement loads."""
    if isinstance(node, ast.Import):
        return {longest_module(alias.name, modules) for alias in node.names} - {None}
    base = node.module or ""
    if node.level:  # relative: from the package of this module, up level - 1 more
        package = module.split(".") if is_package else module.split(".")[:-1]
        package = package[:len(package) - (node.level - 1)]
        base = ".".join(package + ([base] if base else []))
    if not base.startswith("course_lib"):
        return set()
    found = {f"{base}.{alias.name}" if f"{base}.{alias.name}" in modules else base for alias in node.names}
    return {longest_module(name, modules) for name in found} - {None}


def longest_module(name: str, modules: dict[str, Path]) -> str | None:
    """``name`` itself, or the longest leading part of it that is a course_lib module."""
    parts = name.split(".")
    for end in range(len(parts), 0, -1):
        if ".".join(parts[:end]) in modules:
            return ".".join(parts[:end])
    return None


def import_graph() -> dict[str, set[str]]:
    modules = all_modules()
    graph = {}
    for module, path in modules.items():
        tree = ast.parse(path.read_text(), filename=str(path))
        edges = set()
        for node in ast.walk(tree):
            if isinstance(node, (ast.Import, ast.ImportFrom)):
                edges |= imported(node, module, path.name == "__init__.py", modules)
        graph[module] = edges - {module}
    return graph


def cycles(graph: dict[str, set[str]]) -> list[set[str]]:
    """Strongly connected components of more than one module (Tarjan's algorithm, iterative)."""
    index, low, on_stack, stack, found, counter = {}, {}, set(), [], [], [0]

    def visit(start: str) -> None:
        work = [(start, iter(sorted(graph[start])))]
        index[start] = low[start] = counter[0]
        counter[0] += 1
        stack.append(start)
        on_stack.add(start)
        while work:
            node, children = work[-1]
            child = next(children, None)
            if child is None:
                work.pop()
                if work:
                    low[work[-1][0]] = min(low[work[-1][0]], low[node])
                if low[node] == index[node]:
                    component = set()
                    while True:
                        member = stack.pop()
                        on_stack.discard(member)
                        component.add(member)
                        if member == node:
                            break
                    if len(component) > 1:
                        found.append(component)
            elif child not in index:
                index[child] = low[child] = counter[0]
                counter[0] += 1
                stack.append(child)
                on_stack.add(child)
                work.append((child, iter(sorted(graph[child]))))
            elif child in on_stack:
                low[node] = min(low[node], index[child])

    for module in sorted(graph):
        if module not in index:
            visit(module)
    return found


def test_the_walk_sees_imports_at_module_and_function_level():
    graph = import_graph()
    assert "course_lib.record.config" in graph["course_lib.record"]  # the package's __init__
    assert "course_lib.datasets" in graph["course_lib.salvage.recover"]  # module level
    assert "course_lib.datasets" in graph["course_lib.exercises"]  # inside a function


def test_a_cycle_is_found_through_any_number_of_modules():
    graph = {"a": {"b"}, "b": {"c"}, "c": {"a", "d"}, "d": set(), "e": {"e"}}
    assert cycles(graph) == [{"a", "b", "c"}]  # a module importing itself is no cycle: import_graph drops it


def test_no_import_cycle_beyond_the_known_ones():
    new = [sorted(cycle) for cycle in cycles(import_graph()) if not any(cycle <= known for known in KNOWN_CYCLES)]
    assert not new, f"import cycles among course_lib modules (move the shared code to a module both can import): {new}"


def test_the_stage_packages_are_in_no_cycle():
    stages = ("course_lib.record", "course_lib.datasets", "course_lib.train")
    involved = [sorted(cycle) for cycle in cycles(import_graph())
                if any(module == stage or module.startswith(stage + ".") for module in cycle for stage in stages)]
    assert not involved, involved


def reachable(graph: dict[str, set[str]], start: str) -> set[str]:
    """Every module ``start`` imports, directly or through others."""
    seen, todo = set(), [start]
    while todo:
        for module in graph[todo.pop()] - seen:
            seen.add(module)
            todo.append(module)
    return seen


def test_scenes_and_statistics_lie_below_what_runs_them():
    """What a seeded episode is, and how sure a rate is, must not depend on the code that runs episodes."""
    graph = import_graph()
    runners = {"course_lib.rollout", "course_lib.evaluate", "course_lib.evaluate.success_rate",
               "course_lib.evaluate.suites", "course_lib.evaluate.command", "course_lib.vla.study",
               "course_lib.smolvla.study"}
    assert not reachable(graph, "course_lib.scenes") & runners
    assert graph["course_lib.evaluate.stats"] == graph["course_lib.evaluate.paired"] == set()
