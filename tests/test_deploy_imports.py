"""The modules of ``course_lib.deploy`` import one another without a circle.

Read from the source with ``ast``, not by importing: every ``import`` counts, at module level or inside a
function (a lazy import that hides a circle is still a circle: the two modules still cannot be understood,
tested or moved one without the other).
"""

from __future__ import annotations

import ast
from pathlib import Path

import course_lib.deploy

PACKAGE = "course_lib.deploy"
PACKAGE_DIR = Path(course_lib.deploy.__file__).parent


def deploy_modules() -> dict[str, Path]:
    """Every module of the package by its short name (``server``, ``protocol``…; the package itself: ``__init__``)."""
    return {path.stem: path for path in sorted(PACKAGE_DIR.glob("*.py"))}


def imported_deploy_modules(path: Path, modules: set[str]) -> set[str]:
    """The package's modules that ``path`` imports, wherever in the file the import statement stands."""
    imported: set[str] = set()

    def add(dotted: str) -> None:
        if dotted == PACKAGE:
            imported.add("__init__")
        elif dotted.startswith(PACKAGE + "."):
            imported.add(dotted[len(PACKAGE) + 1:].split(".")[0])

    for node in ast.walk(ast.parse(path.read_text(), filename=str(path))):
        if isinstance(node, ast.Import):
            for alias in node.names:
                add(alias.name)
        elif isinstance(node, ast.ImportFrom):
            if node.level:  # relative: from . import x, from .x import y
                base = PACKAGE if node.level == 1 else PACKAGE.rsplit(".", node.level - 1)[0]
                module = f"{base}.{node.module}" if node.module else base
            else:
                module = node.module or ""
            if module == PACKAGE:  # from course_lib.deploy import server: the module, if it is one
                for alias in node.names:
                    imported.add(alias.name if alias.name in modules else "__init__")
            else:
                add(module)
    imported.discard(path.stem)
    return imported & modules


def import_graph() -> dict[str, set[str]]:
    modules = deploy_modules()
    return {name: imported_deploy_modules(path, set(modules)) for name, path in modules.items()}


def find_cycle(graph: dict[str, set[str]]) -> list[str] | None:
    """One import circle as ``[a, b, ..., a]``, or ``None``: a depth-first search for an edge back to the path."""
    state: dict[str, str] = {}  # "open": on the current path, "done": explored, no circle through it
    path: list[str] = []

    def visit(module: str) -> list[str] | None:
        state[module] = "open"
        path.append(module)
        for target in sorted(graph[module]):
            if state.get(target) == "open":
                return path[path.index(target):] + [target]
            if target not in state and (cycle := visit(target)):
                return cycle
        path.pop()
        state[module] = "done"
        return None

    for module in sorted(graph):
        if module not in state and (cycle := visit(module)):
            return cycle
    return None


def test_the_walker_sees_module_level_and_function_level_imports(tmp_path):
    source = tmp_path / "a.py"
    source.write_text("from course_lib.deploy.protocol import encode\n"
                      "import course_lib.deploy.client as client\n"
                      "from course_lib.deploy import server\n"
                      "def later():\n"
                      "    from course_lib.deploy.grpc_transport import GrpcPolicyServer\n"
                      "    from .safety import SafetyFilter\n")
    modules = {"protocol", "client", "server", "grpc_transport", "safety", "a"}
    assert imported_deploy_modules(source, modules) == {"protocol", "client", "server", "grpc_transport", "safety"}
    assert find_cycle({"a": {"b"}, "b": {"c"}, "c": {"a"}}) == ["a", "b", "c", "a"]
    assert find_cycle({"a": {"b"}, "b": set(), "c": {"a", "b"}}) is None


def test_the_graph_covers_the_package():
    graph = import_graph()
    assert {"server", "grpc_transport", "protocol", "robot_client", "safety"} <= set(graph)
    assert "protocol" in graph["server"]  # the walker found the imports, not an empty graph


def test_no_import_circle_among_the_deploy_modules():
    cycle = find_cycle(import_graph())
    assert cycle is None, (f"import circle in {PACKAGE}: {' -> '.join(cycle)}; move what they share into a "
                           "module below both")
