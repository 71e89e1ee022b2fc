"""The package's layering (``torchparse/_layers.py``), read from the syntax tree of every module:
no module imports one of a layer above its own, no modules import each other around a loop, and
an import placed inside a function or block says why in a comment.

Every import counts, at any depth of a module's tree (inside functions and ``if TYPE_CHECKING:``
blocks too), relative or absolute; ``from package import name`` is an import of the submodule
``name`` where there is one, else of the package.
"""

from __future__ import annotations

import ast
from collections import deque
from collections.abc import Sequence
from pathlib import Path
from typing import NamedTuple

from torchparse._layers import LAYERS

PACKAGE = Path(__file__).resolve().parents[1] / "torchparse"


class Import(NamedTuple):
    """One import of a module of the package: what it imports, on which line, and whether it is
    at the module's top level or carries a comment (on its line or the one above)."""

    target: str
    line: int
    explained: bool


def modules_under(package: Path) -> dict[str, Path]:
    """Every module of ``package`` by its dotted name (a package by its ``__init__``)."""
    modules = {}
    for path in sorted(package.rglob("*.py")):
        parts = path.relative_to(package.parent).with_suffix("").parts
        modules[".".join(parts[:-1] if parts[-1] == "__init__" else parts)] = path
    return modules


def imports_of(name: str, path: Path, modules: dict[str, Path]) -> list[Import]:
    """The imports of the package's modules in module ``name`` (at ``path``)."""
    source = path.read_text()
    lines = source.splitlines()
    tree = ast.parse(source, str(path))
    package = name if path.name == "__init__.py" else name.rpartition(".")[0]
    found = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            targets = [alias.name for alias in node.names]
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                parts = package.split(".")
                anchor = ".".join(parts[: len(parts) - node.level + 1])
                base = f"{anchor}.{base}" if base else anchor
            targets = [f"{base}.{alias.name}" if f"{base}.{alias.name}" in modules else base for alias in node.names]
        else:
            continue
        above = lines[node.lineno - 2] if node.lineno > 1 else ""
        commented = "#" in lines[node.lineno - 1] or above.lstrip().startswith("#")
        found += [Import(target, node.lineno, node in tree.body or commented) for target in targets]
    root = name.partition(".")[0]
    return [one for one in found if one.target == root or one.target.startswith(root + ".")]


def layer_of(name: str) -> str | None:
    """The layer of module ``name``: the package or top-level module it belongs to (``None`` for
    the package's own ``__init__``, which stands above every layer)."""
    parts = name.split(".")
    return parts[1] if len(parts) > 1 else None


def layering_problems(package: Path, layers: Sequence[str]) -> list[str]:
    """Everything that breaks the layering of ``package`` under ``layers`` (bottom to top), one
    line each: a module of no declared layer, a declared layer with no module, an import of a
    layer above the importer's, an import inside a function or block without a comment, and a
    loop through each group of modules that import each other."""
    modules = modules_under(package)
    graph = {name: imports_of(name, path, modules) for name, path in modules.items()}
    where = {name: path.relative_to(package.parent).as_posix() for name, path in modules.items()}
    rank = {layer: k for k, layer in enumerate(layers)}
    rank[None] = len(layers)
    problems = [f"{where[name]}: {name} belongs to no declared layer" for name in modules if layer_of(name) not in rank]
    present = {layer_of(name) for name in modules}
    problems += [
        f"the declared layer {layer!r} has no module in {package.name}/" for layer in layers if layer not in present
    ]
    for name, imports in graph.items():
        for one in imports:
            mine, theirs = layer_of(name), layer_of(one.target)
            if mine in rank and theirs in rank and rank[theirs] > rank[mine]:
                problems.append(
                    f"{where[name]}:{one.line}: {name} imports {one.target}, of the layer {theirs or 'above all'}, "
                    f"above its own ({mine})"
                )
            if not one.explained:
                problems.append(
                    f"{where[name]}:{one.line}: {name} imports {one.target} inside a function or block "
                    "without a comment saying why"
                )
    for group, loop in import_loops(graph):
        steps = " -> ".join(f"{one.target} ({where[name]}:{one.line})" for name, one in loop)
        problems.append(f"import cycle among {', '.join(sorted(group))}: {loop[0][0]} -> {steps}")
    return problems


def import_loops(graph: dict[str, list[Import]]) -> list[tuple[set[str], list[tuple[str, Import]]]]:
    """Each group of modules that import each other (a strongly connected component of
    ``graph``, by Tarjan's algorithm) with its shortest loop through the first of them, as
    ``(module, import)`` steps."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    groups: list[set[str]] = []

    def visit(node: str) -> None:
        index[node] = low[node] = len(index)
        stack.append(node)
        for one in graph.get(node, ()):
            if one.target not in index:
                visit(one.target)
                low[node] = min(low[node], low[one.target])
            elif one.target in stack:
                low[node] = min(low[node], index[one.target])
        if low[node] == index[node]:
            group = {stack.pop()}
            while node not in group:
                group.add(stack.pop())
            if len(group) > 1 or any(one.target == node for one in graph.get(node, ())):
                groups.append(group)

    for node in sorted(graph):
        if node not in index:
            visit(node)
    return [(group, _loop_within(min(group), graph, group)) for group in groups]


def _loop_within(start: str, graph: dict[str, list[Import]], group: set[str]) -> list[tuple[str, Import]]:
    """The shortest loop from ``start`` back to it through modules of ``group``."""
    paths: dict[str, list[tuple[str, Import]]] = {start: []}
    queue = deque([start])
    while queue:
        node = queue.popleft()
        for one in graph[node]:
            if one.target == start:
                return [*paths[node], (node, one)]
            if one.target in group and one.target not in paths:
                paths[one.target] = [*paths[node], (node, one)]
                queue.append(one.target)
    raise AssertionError(f"{start} is in no loop of {sorted(group)}")


def _package(root: Path, files: dict[str, str]) -> Path:
    for name, text in files.items():
        (root / "fake" / name).parent.mkdir(parents=True, exist_ok=True)
        (root / "fake" / name).write_text(text)
    return root / "fake"


def test_the_package_keeps_its_layers():
    problems = layering_problems(PACKAGE, LAYERS)
    assert not problems, "\n".join(problems)


def test_the_check_reports_an_upward_import_a_cycle_and_an_undeclared_module(tmp_path):
    """A made-up package: an upward import hidden under TYPE_CHECKING, a cycle closed by an
    import inside a function, and a module of no declared layer; a commented import inside a
    function that points down passes."""
    package = _package(
        tmp_path,
        {
            "__init__.py": "",
            "stray.py": "",
            "low/__init__.py": "",
            "low/a.py": "from typing import TYPE_CHECKING\n\nif TYPE_CHECKING:\n    from ..high.b import B  # typing\n",
            "high/__init__.py": "",
            "high/b.py": "from . import c\n\n\ndef quick():\n    import fake.low  # only when asked: it is slow\n",
            "high/c.py": "import fake.low\n\n\ndef late():\n    from .b import B\n",
        },
    )
    assert layering_problems(package, ("low", "high")) == [
        "fake/stray.py: fake.stray belongs to no declared layer",
        "fake/high/c.py:5: fake.high.c imports fake.high.b inside a function or block without a comment saying why",
        "fake/low/a.py:4: fake.low.a imports fake.high.b, of the layer high, above its own (low)",
        "import cycle among fake.high.b, fake.high.c: fake.high.b -> fake.high.c (fake/high/b.py:1) "
        "-> fake.high.b (fake/high/c.py:5)",
    ]


def test_the_check_counts_a_loop_through_the_package_and_names_a_stale_layer(tmp_path):
    """``from .low import a`` in the package's ``__init__`` and an import of the package back from
    ``a`` close a loop, the package itself standing above every layer; a declared layer may go
    stale."""
    package = _package(
        tmp_path, {"__init__.py": "from .low import a\n", "low/__init__.py": "", "low/a.py": "import fake\n"}
    )
    assert layering_problems(package, ("low", "gone")) == [
        "the declared layer 'gone' has no module in fake/",
        "fake/low/a.py:1: fake.low.a imports fake, of the layer above all, above its own (low)",
        "import cycle among fake, fake.low.a: fake -> fake.low.a (fake/__init__.py:1) -> fake (fake/low/a.py:1)",
    ]
