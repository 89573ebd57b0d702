"""Report import cycles among the project's modules: ``python scripts/import_cycles.py [ROOT]``.

Every ``import`` / ``from ... import`` statement of every project ``.py`` file counts, at module
level or inside a function (a deferred import still ties the two modules together). ``from a import
b`` is an edge to ``a.b`` when that is a project module, else to ``a``. Each strongly connected
component of more than one module is printed with one cycle through it; lines marked ``[top]`` are
cycles whose every edge is a module-level import (those fail at import time, not just in design).
Exit status 1 when there is any cycle.
"""
from __future__ import annotations

import ast
import sys
from pathlib import Path

SKIP_DIRS = {".venv", ".git", "__pycache__", "build", "dist", "results", "node_modules"}


def project_modules(root: Path) -> dict[str, Path]:
    """{dotted module name: file} for every .py file under ``root`` outside SKIP_DIRS."""
    mods = {}
    for p in sorted(root.rglob("*.py")):
        rel = p.relative_to(root)
        if any(part in SKIP_DIRS or part.startswith(".") for part in rel.parts[:-1]):
            continue
        parts = list(rel.with_suffix("").parts)
        if parts[-1] == "__init__":
            parts = parts[:-1]
        if parts:
            mods[".".join(parts)] = p
    return mods


def _resolve(name: str, mods: dict[str, Path]) -> str | None:
    """The longest prefix of ``name`` that is a project module."""
    parts = name.split(".")
    for n in range(len(parts), 0, -1):
        cand = ".".join(parts[:n])
        if cand in mods:
            return cand
    return None


def edges(mod: str, path: Path, mods: dict[str, Path]) -> dict[str, bool]:
    """{imported project module: True if some import of it is at module level}."""
    tree = ast.parse(path.read_text(), str(path))
    is_pkg = path.name == "__init__.py"
    top_level = {id(n) for n in tree.body}
    # Module-level imports also include those under a top-level if / try (still run at import time).
    for node in tree.body:
        if isinstance(node, (ast.If, ast.Try)):
            top_level |= {id(n) for n in ast.walk(node)}
    out: dict[str, bool] = {}

    def add(target: str | None, node) -> None:
        if target and target != mod:
            out[target] = out.get(target, False) or id(node) in top_level

    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            for a in node.names:
                add(_resolve(a.name, mods), node)
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                pkg = mod.split(".") if is_pkg else mod.split(".")[:-1]
                pkg = pkg[: len(pkg) - (node.level - 1)]
                base = ".".join(pkg + ([node.module] if node.module else []))
            else:
                base = node.module or ""
            for a in node.names:
                full = f"{base}.{a.name}" if base else a.name
                add(full if full in mods else _resolve(base, mods), node)
    return out


def strongly_connected(graph: dict[str, dict[str, bool]]) -> list[list[str]]:
    """Tarjan's components of more than one node (iterative)."""
    index, low, on, stack, comps, counter = {}, {}, set(), [], [], [0]
    for start in graph:
        if start in index:
            continue
        work = [(start, iter(graph[start]))]
        index[start] = low[start] = counter[0]
        counter[0] += 1
        stack.append(start)
        on.add(start)
        while work:
            v, it = work[-1]
            nxt = next(it, None)
            if nxt is None:
                work.pop()
                if work:
                    low[work[-1][0]] = min(low[work[-1][0]], low[v])
                if low[v] == index[v]:
                    comp = []
                    while True:
                        w = stack.pop()
                        on.discard(w)
                        comp.append(w)
                        if w == v:
                            break
                    if len(comp) > 1:
                        comps.append(sorted(comp))
                continue
            if nxt not in graph:
                continue
            if nxt not in index:
                index[nxt] = low[nxt] = counter[0]
                counter[0] += 1
                stack.append(nxt)
                on.add(nxt)
                work.append((nxt, iter(graph[nxt])))
            elif nxt in on:
                low[v] = min(low[v], index[nxt])
    return comps


def a_cycle(graph: dict[str, dict[str, bool]], comp: list[str]) -> list[str]:
    """One cycle through the component's first module (breadth-first, so a shortest one)."""
    members, start = set(comp), comp[0]
    prev, frontier = {start: None}, [start]
    while frontier:
        nxt = []
        for v in frontier:
            for w in graph[v]:
                if w == start:
                    path = [v]
                    while prev[path[-1]] is not None:
                        path.append(prev[path[-1]])
                    return path[::-1] + [start]
                if w in members and w not in prev:
                    prev[w] = v
                    nxt.append(w)
        frontier = nxt
    return comp


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    root = Path(argv[0] if argv else Path(__file__).resolve().parent.parent)
    mods = project_modules(root)
    graph = {m: edges(m, p, mods) for m, p in mods.items()}
    top = {m: {t: True for t, lvl in e.items() if lvl} for m, e in graph.items()}
    comps = strongly_connected(graph)
    top_comps = {tuple(c) for c in strongly_connected(top)}
    for comp in comps:
        cyc = a_cycle(graph, comp)
        print(f"cycle ({len(comp)} modules): {' -> '.join(cyc)}")
    for comp in sorted(top_comps):
        print(f"[top] cycle of module-level imports: {' -> '.join(a_cycle(top, list(comp)))}")
    print(f"{len(mods)} modules, {sum(len(e) for e in graph.values())} import edges, {len(comps)} cycles")
    return 1 if comps else 0


if __name__ == "__main__":
    raise SystemExit(main())
