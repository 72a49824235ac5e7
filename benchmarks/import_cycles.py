"""Import cycles inside a package, read from the source with ``ast`` (nothing is imported).

Every ``import`` / ``from ... import`` in every module counts, module-level or inside a
function, so a cycle hidden in a function body still shows. Two graphs come out: module ->
imported modules of the package, and the same grouped by first-level part (``weathergen.depth``
for ``weathergen.depth.lidar``, ``weathergen.sampling`` for itself). Each strongly connected
component with more than one node is printed as a cycle.

    python benchmarks/import_cycles.py            # weathergen, exit status 1 if any cycle
    python benchmarks/import_cycles.py --package runkit
"""

from __future__ import annotations

import argparse
import ast
import sys
from collections.abc import Iterable
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]

Graph = dict[str, set[str]]


def module_names(package_dir: Path) -> dict[str, Path]:
    """Dotted module name -> source file for every ``.py`` under ``package_dir``."""
    base = package_dir.parent
    names = {}
    for path in sorted(package_dir.rglob("*.py")):
        parts = list(path.relative_to(base).with_suffix("").parts)
        if parts[-1] == "__init__":
            parts.pop()
        names[".".join(parts)] = path
    return names


def _imported(tree: ast.AST, module: str, is_package: bool, names: set[str]) -> Iterable[str]:
    """The modules of ``names`` every import statement in ``tree`` refers to: ``import a.b``
    counts ``a.b``; ``from a import b`` counts ``a.b`` when that is a module, else ``a``; a
    name that is no module counts its nearest enclosing one."""
    here = module if is_package else module.rpartition(".")[0]
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            candidates = [alias.name for alias in node.names]
        elif isinstance(node, ast.ImportFrom):
            anchor = here.rsplit(".", node.level - 1)[0] if node.level > 1 else here
            if not node.level:
                source = node.module or ""
            else:
                source = f"{anchor}.{node.module}" if node.module else anchor
            candidates = [
                f"{source}.{alias.name}" if f"{source}.{alias.name}" in names else source
                for alias in node.names
            ]
        else:
            continue
        for name in candidates:
            while name and name not in names:
                name = name.rpartition(".")[0]
            if name:
                yield name


def module_graph(package_dir: Path) -> Graph:
    """Module -> the package's modules it imports (see :func:`_imported`)."""
    names = module_names(package_dir)
    graph: Graph = {}
    for module, path in names.items():
        tree = ast.parse(path.read_text(encoding="utf-8"), filename=str(path))
        found = _imported(tree, module, path.name == "__init__.py", set(names))
        graph[module] = set(found) - {module}
    return graph


def package_imports(root: Path, packages: Iterable[str]) -> Graph:
    """Top-level package -> the others of ``packages`` (folders under ``root``) its modules
    import, resolved as :func:`module_graph` resolves them."""
    names: dict[str, Path] = {}
    for package in packages:
        names.update(module_names(root / package))
    known = set(names)
    out: Graph = {module.split(".")[0]: set() for module in names}
    for module, path in names.items():
        tree = ast.parse(path.read_text(encoding="utf-8"), filename=str(path))
        top = module.split(".")[0]
        out[top].update(
            n.split(".")[0] for n in _imported(tree, module, path.name == "__init__.py", known)
        )
        out[top].discard(top)
    return out


def group_of(module: str, depth: int = 2) -> str:
    """The first ``depth`` parts of a dotted name: its subpackage or top-level module."""
    return ".".join(module.split(".")[:depth])


def grouped(graph: Graph) -> Graph:
    """``graph`` with each module replaced by :func:`group_of`, self-edges dropped."""
    out: Graph = {}
    for module, targets in graph.items():
        group = group_of(module)
        out.setdefault(group, set()).update(group_of(t) for t in targets)
        out[group].discard(group)
    return out


def cycles(graph: Graph) -> list[list[str]]:
    """Strongly connected components of more than one node (Tarjan), each sorted."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    found: list[list[str]] = []

    def visit(node: str) -> None:
        index[node] = low[node] = len(index)
        stack.append(node)
        on_stack.add(node)
        for nxt in sorted(graph.get(node, ())):
            if nxt not in index:
                visit(nxt)
                low[node] = min(low[node], low[nxt])
            elif nxt in on_stack:
                low[node] = min(low[node], index[nxt])
        if low[node] == index[node]:
            component = []
            while True:
                top = stack.pop()
                on_stack.discard(top)
                component.append(top)
                if top == node:
                    break
            if len(component) > 1:
                found.append(sorted(component))

    for node in sorted(graph):
        if node not in index:
            visit(node)
    return sorted(found)


def report(graph: Graph, label: str) -> list[str]:
    """One line per cycle, each edge inside it spelled out."""
    lines = []
    for component in cycles(graph):
        members = set(component)
        edges = [f"{a} -> {b}" for a in component for b in sorted(graph[a] & members)]
        lines.append(f"{label} cycle: {' <-> '.join(component)}  ({'; '.join(edges)})")
    return lines


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--package", default="weathergen", help="folder under the repo root")
    args = parser.parse_args(argv)
    graph = module_graph(ROOT / args.package)
    lines = report(grouped(graph), "package") + report(graph, "module")
    print("\n".join(lines) if lines else f"{args.package}: no import cycles")
    return 1 if lines else 0


if __name__ == "__main__":
    sys.exit(main())
