"""The shape of a package: its longest functions and its import cycles.

    python tools/structure.py [PACKAGE_DIR] [--max-lines 80]

Prints the longest functions (lines from ``def`` to the last line of the body)
and every import cycle between the package's modules, counting imports inside
functions and ``TYPE_CHECKING`` blocks too (a cycle hidden in a function is
still a cycle). Exits 1 if a function is longer than ``--max-lines`` or a cycle
exists. ``tests/test_structure.py`` runs the same checks on ``rl_lab``.
"""

from __future__ import annotations

import argparse
import ast
import sys
from pathlib import Path


def modules(package_dir: Path) -> dict[str, Path]:
    """Dotted module name -> file, for every ``.py`` under ``package_dir``."""
    root = package_dir.parent
    out = {}
    for path in sorted(package_dir.rglob("*.py")):
        parts = list(path.relative_to(root).with_suffix("").parts)
        if parts[-1] == "__init__":
            parts.pop()
        out[".".join(parts)] = path
    return out


def _imported(node: ast.AST, module: str, is_package: bool) -> list[str]:
    if isinstance(node, ast.Import):
        return [alias.name for alias in node.names]
    if isinstance(node, ast.ImportFrom):
        if node.level:  # relative: from .x import y
            base = module.split(".") if is_package else module.split(".")[:-1]
            base = base[: len(base) - node.level + 1]
            target = ".".join(base + ([node.module] if node.module else []))
        else:
            target = node.module or ""
        # "from pkg import name" imports pkg, and pkg.name where that is a module
        return [target] + [f"{target}.{alias.name}" for alias in node.names]
    return []


def import_graph(mods: dict[str, Path]) -> dict[str, set[str]]:
    """Module -> the package's modules it imports, anywhere in its code."""
    graph: dict[str, set[str]] = {}
    for name, path in mods.items():
        tree = ast.parse(path.read_text(), filename=str(path))
        targets = set()
        for node in ast.walk(tree):
            targets.update(t for t in _imported(node, name, path.name == "__init__.py") if t in mods)
        graph[name] = targets - {name}
    return graph


def cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """Strongly connected components with more than one module (Tarjan's algorithm)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    found: list[list[str]] = []

    def visit(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        on_stack.add(v)
        for w in sorted(graph.get(v, ())):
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
                found.append(sorted(component))

    for v in sorted(graph):
        if v not in index:
            visit(v)
    return found


def function_lengths(mods: dict[str, Path]) -> list[tuple[int, str]]:
    """(lines, "module:function") for every function and method, longest first."""
    out = []
    for name, path in mods.items():
        for node in ast.walk(ast.parse(path.read_text(), filename=str(path))):
            if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
                out.append((node.end_lineno - node.lineno + 1, f"{name}:{node.name}"))
    return sorted(out, reverse=True)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("package", nargs="?", default=str(Path(__file__).resolve().parents[1] / "rl_lab"))
    ap.add_argument("--max-lines", type=int, default=80)
    args = ap.parse_args()
    mods = modules(Path(args.package))
    lengths = function_lengths(mods)
    found = cycles(import_graph(mods))
    print("longest functions: " + ", ".join(f"{n} {where}" for n, where in lengths[:5]))
    print("import cycles: " + ("; ".join(" <-> ".join(c) for c in found) if found else "none"))
    longest = lengths[0][0] if lengths else 0
    print(f"{len(mods)} modules, longest function {longest} lines (max {args.max_lines}), {len(found)} import cycle(s)")
    if longest > args.max_lines or found:
        sys.exit(1)


if __name__ == "__main__":
    main()
