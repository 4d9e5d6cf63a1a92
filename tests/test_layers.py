"""The package's imports: no cycle, and no layer importing from a layer above it.

Every module of ``fingerik_torch`` is parsed with ``ast``; every import counts, at module level, inside
functions and under ``if TYPE_CHECKING:``. A package ``__init__`` that re-exports names is looked
through: ``from fingerik_torch.tree import KinematicTree`` is an edge to ``fingerik_torch.tree.tree``,
the module that defines it (the lazy ``_LAZY`` table of ``fingerik_torch/__init__.py`` included), and what
a package's ``__init__`` imports from its own modules is not an edge.
"""

from __future__ import annotations

import ast
from collections.abc import Iterable, Mapping
from pathlib import Path

import pytest

import fingerik_torch

PACKAGE = "fingerik_torch"

Layers = tuple[tuple[str, tuple[tuple[str, ...], ...]], ...]

LAYERS: Layers = (
    ("foundation", (("spec", "status", "result", "_checks", "_deprecation"),)),
    ("planar kinematics", (("kinematics", "workspace", "bounded", "geometry"),)),
    ("models", (("finger", "tree", "model"),)),
    ("URDF", (("urdf",),)),
    ("solvers and the learner", (("solve",), ("learn",))),
    ("retargeting", (("retarget",),)),
    ("application helpers", (("output", "draw"),)),
    ("applications", (("reproduce",), ("benchmark",))),
    ("the command line", (("cli",),)),
)
"""Bottom to top, each layer one or more groups. A module's place is that of its first name below the package
(``fingerik_torch.x`` or ``fingerik_torch.x.y``: ``x``). A module may import from its own group (without a
cycle) and from the layers below, not from a layer above nor from another group of its own layer (the
solvers and the learner know nothing of each other; neither do the reproduction and the benchmark)."""


def _module_name(path: Path, root: Path) -> str:
    parts = list(path.relative_to(root.parent).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


def _imported(tree: ast.AST, name: str, is_package: bool) -> Iterable[tuple[str, str | None, str]]:
    """``(module, imported name or None, the name it binds)`` for every import in ``tree``, relative ones resolved."""
    package = name if is_package else name.rpartition(".")[0]
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            for alias in node.names:
                yield alias.name, None, alias.asname or alias.name.partition(".")[0]
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".")[: len(package.split(".")) - node.level + 1]
                module = ".".join([*base, node.module] if node.module else base)
            else:
                module = node.module or ""
            for alias in node.names:
                yield module, alias.name, alias.asname or alias.name


def _within(module: str, package: str) -> bool:
    return module == package or module.startswith(f"{package}.")


def _lazy_table(tree: ast.AST, name: str) -> dict[str, str]:
    """A package's ``_LAZY = {"public name": "submodule", ...}`` table, as public name -> module."""
    for node in ast.walk(tree):
        if isinstance(node, ast.Assign) and any(isinstance(t, ast.Name) and t.id == "_LAZY" for t in node.targets):
            return {public: f"{name}.{module}" for public, module in ast.literal_eval(node.value).items()}
    return {}


def import_graph(root: Path) -> dict[str, set[str]]:
    """Module -> the package's modules it imports, package re-exports looked through."""
    sources = {_module_name(path, root): path for path in sorted(root.rglob("*.py"))}
    packages = {name for name, path in sources.items() if path.name == "__init__.py"}
    imports: dict[str, list[tuple[str, str | None, str]]] = {}
    reexports: dict[str, dict[str, str]] = {}  # package -> re-exported name -> module it comes from
    for name, path in sources.items():
        tree = ast.parse(path.read_text(encoding="utf-8"), filename=str(path))
        imports[name] = list(_imported(tree, name, name in packages))
        if name in packages:
            table = _lazy_table(tree, name)
            for module, imported, bound in imports[name]:
                if imported is not None and f"{module}.{imported}" not in sources:
                    table.setdefault(bound, module)
            reexports[name] = table
            # what a package imports from its own modules is what it re-exports, looked through, not an edge;
            # its imports from elsewhere (for its own code, or re-exported) are edges
            imports[name] = [item for item in imports[name] if not _within(item[0], name)]

    def resolve(module: str, imported: str | None, seen: frozenset[str] = frozenset()) -> str | None:
        if imported is not None and f"{module}.{imported}" in sources:
            return f"{module}.{imported}"  # `from package import submodule`
        if module in reexports and imported in reexports[module] and module not in seen:
            return resolve(reexports[module][imported], imported, seen | {module})
        return module if module in sources else None

    graph: dict[str, set[str]] = {}
    for name in sources:
        targets = (resolve(module, imported) for module, imported, _ in imports[name] if module.startswith(PACKAGE))
        graph[name] = {target for target in targets if target is not None and target != name}
    return graph


def place_of(module: str, layers: Layers = LAYERS) -> tuple[int, int]:
    """``(layer, group)`` of a module."""
    parts = module.split(".")
    first = parts[1] if len(parts) > 1 else ""
    for layer, (_, groups) in enumerate(layers):
        for group, members in enumerate(groups):
            if first in members:
                return layer, group
    raise AssertionError(f"{module} is in no layer: add {first!r} to one of LAYERS")


def upward_imports(graph: Mapping[str, set[str]], layers: Layers = LAYERS) -> list[str]:
    """Every import from a module into a layer above its own or into another group of its own layer, as
    'a (its layer) imports b (its layer)'."""
    found = []
    for module, targets in sorted(graph.items()):
        if module == PACKAGE:
            continue
        for target in sorted(targets):
            if target == PACKAGE:
                continue
            (layer, group), (target_layer, target_group) = place_of(module, layers), place_of(target, layers)
            if target_layer > layer or (target_layer == layer and target_group != group):
                found.append(f"{module} ({layers[layer][0]}) imports {target} ({layers[target_layer][0]})")
    return found


def cycles(graph: Mapping[str, set[str]]) -> list[list[str]]:
    """The strongly connected components of more than one module (or a module importing itself), sorted."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    found: list[list[str]] = []
    for start in sorted(graph):  # Tarjan's algorithm, iteratively (no recursion limit)
        if start in index:
            continue
        work = [(start, iter(sorted(graph[start])))]
        index[start] = low[start] = len(index)
        stack.append(start)
        on_stack.add(start)
        while work:
            node, successors = work[-1]
            for successor in successors:
                if successor not in graph:
                    continue
                if successor not in index:
                    index[successor] = low[successor] = len(index)
                    stack.append(successor)
                    on_stack.add(successor)
                    work.append((successor, iter(sorted(graph[successor]))))
                    break
                if successor in on_stack:
                    low[node] = min(low[node], index[successor])
            else:
                work.pop()
                if work:
                    low[work[-1][0]] = min(low[work[-1][0]], low[node])
                if low[node] == index[node]:
                    component = []
                    while True:
                        member = stack.pop()
                        on_stack.discard(member)
                        component.append(member)
                        if member == node:
                            break
                    if len(component) > 1 or node in graph[node]:
                        found.append(sorted(component))
    return sorted(found)


@pytest.fixture(scope="module")
def graph() -> dict[str, set[str]]:
    return import_graph(Path(fingerik_torch.__file__).parent)


def test_the_graph_sees_the_package(graph):
    assert "fingerik_torch.solve.lm" in graph
    assert "fingerik_torch.tree.tree" in graph["fingerik_torch.urdf.load"]
    for module in graph:
        if module != PACKAGE:
            place_of(module)  # every module is in a layer


def test_no_import_cycle(graph):
    found = cycles(graph)
    assert not found, "import cycles:\n" + "\n".join(" <-> ".join(cycle) for cycle in found)


def test_no_upward_import(graph):
    found = upward_imports(graph)
    assert not found, "imports from a layer above or from another group of the same layer:\n" + "\n".join(found)


# The checker itself, on small synthetic packages.

SYNTHETIC_LAYERS: Layers = (("low", (("spec",),)), ("middle", (("tree",),)), ("high", (("solve",), ("learn",))))


def _write_package(root: Path, files: Mapping[str, str]) -> Path:
    package = root / PACKAGE
    for relative, text in files.items():
        path = package / relative
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(text, encoding="utf-8")
    return package


def test_checker_finds_a_cycle_through_a_function_level_import(tmp_path):
    package = _write_package(
        tmp_path,
        {
            "__init__.py": "",
            "solve/__init__.py": "",
            "solve/a.py": "from .b import B\n",
            "solve/b.py": "def f():\n    from fingerik_torch.solve import c\n",
            "solve/c.py": "from . import a\n",
            "solve/d.py": "from .a import A\n",
        },
    )
    assert cycles(import_graph(package)) == [
        ["fingerik_torch.solve.a", "fingerik_torch.solve.b", "fingerik_torch.solve.c"]
    ]


def test_checker_finds_an_upward_import_through_a_reexport(tmp_path):
    package = _write_package(
        tmp_path,
        {
            "__init__.py": "_LAZY = {'solve_it': 'solve.core'}\n",
            "spec.py": "",
            "tree/__init__.py": "from .tree import Tree\n",
            "tree/tree.py": "from ..spec import X\n\ndef g():\n    from fingerik_torch import solve_it\n",
            "solve/__init__.py": "",
            "solve/core.py": "from ..tree import Tree\n",
            "learn/__init__.py": "",
            "learn/online.py": "from fingerik_torch.solve.core import Result\n",
        },
    )
    graph = import_graph(package)
    assert graph["fingerik_torch.solve.core"] == {"fingerik_torch.tree.tree"}
    assert upward_imports(graph, SYNTHETIC_LAYERS) == [
        "fingerik_torch.learn.online (high) imports fingerik_torch.solve.core (high)",
        "fingerik_torch.tree.tree (middle) imports fingerik_torch.solve.core (high)",
    ]
    assert cycles(graph) == [["fingerik_torch.solve.core", "fingerik_torch.tree.tree"]]


def test_checker_passes_a_clean_package(tmp_path):
    package = _write_package(
        tmp_path,
        {
            "__init__.py": "from .tree.tree import Tree\n",
            "spec.py": "",
            "tree/__init__.py": "from .tree import Tree\n\n__all__ = ['Tree']\n",
            "tree/tree.py": "from fingerik_torch.spec import X\nimport fingerik_torch.spec\n",
            "solve/__init__.py": "",
            "solve/core.py": "from ..tree import Tree\nfrom fingerik_torch import spec\n",
        },
    )
    graph = import_graph(package)
    assert graph["fingerik_torch.solve.core"] == {"fingerik_torch.tree.tree", "fingerik_torch.spec"}
    assert upward_imports(graph, SYNTHETIC_LAYERS) == []
    assert cycles(graph) == []
