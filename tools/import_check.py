#!/usr/bin/env python3
"""Check the package's import graph. Run from the repository's root:

    python tools/import_check.py        (exit 0: no problem)

Three rules:

1. **Layers.** The package's top-level parts form a stack (``LAYERS``, lowest first); a
   module may import from its own part and the parts below it, never from one above.
   ``rheojax/__init__.py`` re-exports the public API and is exempt.
2. **No cycles** between modules (imports inside functions count too).
3. **No private names across modules**: a module never imports another module's
   underscored names. Underscored *modules* are the package's internals and may be
   imported anywhere inside the package (as diffrax's ``_solver`` modules are).
"""

from __future__ import annotations

import ast
import sys
from pathlib import Path

PACKAGE = "rheojax"
# lowest first: each part builds on those before it
LAYERS = ["_resources", "plot", "mesh", "fe", "sim", "io", "estimate", "sweep", "cli"]


def module_name(path: Path, root: Path) -> str:
    """Dotted name below the package ('' for the package's own __init__)."""
    parts = list(path.relative_to(root).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts = parts[:-1]
    return ".".join(parts)


def is_package(path: Path) -> bool:
    return path.name == "__init__.py"


def resolve(mod: str, package: bool, node: ast.ImportFrom) -> str | None:
    """The absolute dotted name (below the package) that ``from ... import`` reads."""
    if node.level == 0:
        name = node.module or ""
        if name == PACKAGE:
            return ""
        if name.startswith(PACKAGE + "."):
            return name[len(PACKAGE) + 1 :]
        return None
    here = mod.split(".") if mod else []
    base = here if package else here[:-1]
    up = node.level - 1
    if up > len(base):
        return None
    base = base[: len(base) - up] if up else base
    tail = (node.module or "").split(".") if node.module else []
    return ".".join(base + tail)


def graph(root: Path) -> tuple[dict[str, set[str]], list[str], set[str]]:
    files = {module_name(p, root): p for p in root.rglob("*.py")}
    modules = set(files)
    edges: dict[str, set[str]] = {}
    private: list[str] = []
    for mod, path in files.items():
        deps: set[str] = set()
        for node in ast.walk(ast.parse(path.read_text())):
            if not isinstance(node, ast.ImportFrom):
                continue
            target = resolve(mod, is_package(path), node)
            if target is None:
                continue
            for alias in node.names:
                sub = f"{target}.{alias.name}" if target else alias.name
                if sub in modules:  # from pkg import submodule
                    deps.add(sub)
                    continue
                if target in modules:
                    deps.add(target)
                    if alias.name.startswith("_") and not alias.name.startswith("__") and target != mod:
                        private.append(f"{mod or PACKAGE} imports {target or PACKAGE}.{alias.name}")
        deps.discard(mod)
        edges[mod] = deps
    return edges, private, modules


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


def layer(mod: str) -> int | None:
    top = mod.split(".")[0] if mod else ""
    return LAYERS.index(top) if top in LAYERS else None


def layer_problems(edges: dict[str, set[str]], modules: set[str]) -> list[str]:
    out = []
    unplaced = sorted({m.split(".")[0] for m in modules if m and layer(m) is None})
    out += [f"{PACKAGE}.{m} is in no layer (add it to LAYERS)" for m in unplaced]
    for mod, deps in edges.items():
        if not mod:  # the package's __init__ re-exports every layer
            continue
        lm = layer(mod)
        for d in sorted(deps):
            ld = layer(d) if d else len(LAYERS)
            if lm is not None and ld is not None and ld > lm:
                out.append(f"{mod} imports {d or PACKAGE}: layer {LAYERS[lm]!r} is below {(LAYERS + [PACKAGE])[ld]!r}")
    return out


def main() -> int:
    root = Path(PACKAGE)
    edges, private, modules = graph(root)
    # the package's own __init__ takes part in no cycle check (it imports every layer lazily)
    inner = {m: {d for d in ds if d} for m, ds in edges.items() if m}
    problems = layer_problems(edges, modules) + [" -> ".join(c) for c in cycles(inner)] + private
    for p in problems:
        print(p)
    print(f"imports: {len(problems)} problems ({len(modules)} modules, layers {' < '.join(LAYERS)})")
    return 1 if problems else 0


if __name__ == "__main__":
    sys.exit(main())
