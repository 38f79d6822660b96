"""The service's layers, read from its source: nothing the core imports imports the core back (a run procedure,
the store, the schedules' parsing are the core's own parts or ports), and no module-level import circles."""

from __future__ import annotations

import ast
import pathlib

ROOT = pathlib.Path(__file__).resolve().parents[2] / "pantilt_service"


def module_graph() -> dict[str, set[str]]:
    files = {}
    for p in ROOT.rglob("*.py"):
        parts = p.relative_to(ROOT.parent).with_suffix("").parts
        files[".".join(parts[:-1] if parts[-1] == "__init__" else parts)] = p
    graph = {}
    for name, path in files.items():
        package = name if path.name == "__init__.py" else name.rpartition(".")[0]
        deps = set()
        for node in ast.parse(path.read_text()).body:   # module level: a function's own import is lazy by design
            if isinstance(node, ast.Import):
                deps.update(a.name for a in node.names)
            elif isinstance(node, ast.ImportFrom):
                base = node.module or ""
                if node.level:
                    up = package.split(".")[:len(package.split(".")) - (node.level - 1)]
                    base = ".".join(up) + (f".{node.module}" if node.module else "")
                deps.update(f"{base}.{a.name}" for a in node.names)
                if node.module:
                    deps.add(base)
        graph[name] = {d for d in deps if d in files and d != name}
    return graph


def test_nothing_below_the_core_imports_the_core():
    graph = module_graph()
    core = {m for m in graph if m.startswith("pantilt_service.core")}
    below, todo = set(), [d for c in core for d in graph[c] if d not in core]
    while todo:
        m = todo.pop()
        if m not in below:
            below.add(m)
            todo.extend(d for d in graph[m] if d not in core)
    back = {m: sorted(graph[m] & core) for m in below if graph[m] & core}
    assert back == {}, back
    assert "pantilt_service.store" not in below     # the core's port, implemented by store.py, built by the app


def test_no_import_circles():
    graph = module_graph()
    index, low, stack, on, circles = {}, {}, [], set(), []

    def visit(v):
        index[v] = low[v] = len(index)
        stack.append(v)
        on.add(v)
        for w in graph[v]:
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop()
                on.discard(w)
                comp.append(w)
                if w == v:
                    break
            if len(comp) > 1:
                circles.append(sorted(comp))
    for v in sorted(graph):
        if v not in index:
            visit(v)
    assert circles == []
