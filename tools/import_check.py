#!/usr/bin/env python3
"""Check the package's import graph: no cycles (imports inside functions count too) and
no module importing another module's private (underscore) names. Run from the
repository's root:  python tools/import_check.py   (exit 0: no problem)."""

from __future__ import annotations

import ast
import sys
from pathlib import Path


def module_graph(pkg: Path) -> tuple[dict[str, set[str]], list[str]]:
    """Edges module -> modules it imports (within the package), and private imports."""
    mods = {p.stem: p for p in pkg.glob("*.py")}
    edges: dict[str, set[str]] = {}
    private: list[str] = []
    for name, path in mods.items():
        deps: set[str] = set()
        for node in ast.walk(ast.parse(path.read_text())):
            if not isinstance(node, ast.ImportFrom):
                continue
            if node.level >= 1:
                target = (node.module or "").split(".")[0]
            elif (node.module or "").startswith(pkg.name + "."):
                target = node.module.split(".")[1]
            else:
                continue
            if not target:  # from . import x
                deps |= {a.name for a in node.names if a.name in mods and a.name != name}
                continue
            if target in mods and target != name:
                deps.add(target)
                private += [
                    f"{name} imports {target}.{a.name}"
                    for a in node.names
                    if a.name.startswith("_") and not a.name.startswith("__")
                ]
        edges[name] = deps
    return edges, private


def cycles(edges: dict[str, set[str]]) -> list[list[str]]:
    found, state = [], {}

    def visit(n: str, stack: list[str]) -> None:
        state[n] = 1
        stack.append(n)
        for m in sorted(edges.get(n, ())):
            if state.get(m) == 1:
                found.append(stack[stack.index(m) :] + [m])
            elif not state.get(m):
                visit(m, stack)
        stack.pop()
        state[n] = 2

    for n in sorted(edges):
        if not state.get(n):
            visit(n, [])
    return found


def main() -> int:
    edges, private = module_graph(Path("rheojax"))
    problems = [" -> ".join(c) for c in cycles(edges)] + private
    for p in problems:
        print(p)
    print(f"imports: {len(problems)} problems ({len(edges)} modules)")
    return 1 if problems else 0


if __name__ == "__main__":
    sys.exit(main())
