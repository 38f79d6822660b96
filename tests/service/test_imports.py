"""The shape issue 20 asks of pantilt_service's imports, read with ``ast`` (nothing is imported):

- one composition root: only ``compose.py`` builds the store, the service and ``Control``;
- the core imports only itself and the parts below it (the configuration), and nothing below the
  core imports the core back;
- no door imports another door or the CLI;
- no import cycles among pantilt_service modules, counting imports inside functions (a lazy import
  hides a cycle from Python, not from the design).

What still breaks a rule is listed below with its reason; an exception that is no longer needed
fails too, so the lists only shrink.
"""

from __future__ import annotations

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
PACKAGE = ROOT / "pantilt_service"

#: the modules outside core/ that the core may import (the store is an adapter of the core's port, core/ports.py)
BELOW_CORE = {"config", "metrics", "camera_feed"}
#: the doors, by the modules each one is made of (the dashboard's files are served by REST and the fleet front)
DOORS = {"rest": ("app", "api"), "onvif": ("onvif",), "mqtt": ("mqtt",), "fleet": ("fleet",),
         "rotctld": ("rotctld",), "rtsp": ("rtsp",)}
CLI = ("cli", "commands")
BUILT_ONLY_BY_THE_ROOT = {"Store", "Service", "Control"}

#: (module, imported module): why it stays for now
DOOR_IMPORTS_DOOR = {
    ("fleet.directory", "mqtt.client"): "the fleet front is an MQTT client of the sites' doors: it speaks their "
                                        "topics through the same broker link",
    ("fleet.directory", "mqtt.topics"): "the topic layout is the MQTT door's contract, read by the fleet front",
    ("fleet.automations", "mqtt"): "the fleet's automations answer over MQTT in the door's wire (below)",
    ("fleet.automations", "mqtt.wire"): "a command payload to a command and its Meta, and the reply's shape: the "
                                        "MQTT wire every MQTT speaker of pantilt shares",
    ("fleet.automations", "mqtt.client"): "MQTT 5 properties, as the directory's link",
}
ROOT_BUILDS: dict = {}


def _name(path: Path) -> str:
    parts = list(path.relative_to(PACKAGE).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts = parts[:-1]
    return ".".join(parts)


MODULES = {_name(p): p for p in PACKAGE.rglob("*.py")}
TREES = {m: ast.parse(p.read_text(), str(p)) for m, p in MODULES.items()}   # parsed once for every rule


def _resolve(target: str) -> str | None:
    """The pantilt_service module ``target`` (dotted, without the package) is, or is in."""
    while target and target not in MODULES:
        target = target.rpartition(".")[0]
    return target or None


def _imports(module: str) -> set[str]:
    path = MODULES[module]
    package = module if path.name == "__init__.py" else module.rpartition(".")[0]
    out = set()
    for node in ast.walk(TREES[module]):
        if isinstance(node, ast.Import):
            names = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".") if package else []
                base = base[:len(base) - (node.level - 1)]
                base = ".".join(base + ([node.module] if node.module else []))
                base = f"pantilt_service.{base}" if base else "pantilt_service"
            else:
                base = node.module or ""
            names = [f"{base}.{a.name}" for a in node.names] + [base]
        else:
            continue
        for n in names:
            if n == "pantilt_service" or n.startswith("pantilt_service."):
                target = _resolve(n.removeprefix("pantilt_service").lstrip("."))
                if target is not None and target != module:
                    out.add(target)
    return out


GRAPH = {m: _imports(m) for m in MODULES}


def _under(module: str, roots) -> bool:
    return any(module == r or module.startswith(r + ".") for r in roots)


def _door_of(module: str) -> str | None:
    return next((door for door, roots in DOORS.items() if _under(module, roots)), None)


def _check(found: set, allowed: dict, what: str) -> None:
    unexplained = sorted(found - set(allowed))
    assert not unexplained, f"{what}: {unexplained}"
    stale = sorted(k for k in set(allowed) - found if k[0] in MODULES)
    assert not stale, f"listed as {what} but no longer so (take them off the list): {stale}"


def test_the_graph_is_read():
    # the reader must see what is plainly there, or every rule below passes on nothing
    assert "core.control" in GRAPH["compose"] and "core.errors" in GRAPH["edge.error_table"]
    assert "compose" in GRAPH["commands.local"]


def test_one_composition_root_builds_the_core():
    """The CLI once built its own store, service and Control (core/local.py): a second composition root."""
    found = set()
    for module, tree in TREES.items():
        if module == "compose":
            continue
        for node in ast.walk(tree):
            if isinstance(node, ast.Call):
                f = node.func
                name = f.id if isinstance(f, ast.Name) else f.attr if isinstance(f, ast.Attribute) else None
                if name in BUILT_ONLY_BY_THE_ROOT:
                    found.add((module, name))
    _check(found, ROOT_BUILDS, "a core part built outside compose.py")


def test_the_core_imports_only_itself_and_what_is_below_it():
    found = {(m, t) for m, ts in GRAPH.items() if _under(m, ("core",)) for t in ts
             if not _under(t, ("core",)) and t not in BELOW_CORE}
    assert not found, f"the core imports from above it: {sorted(found)}"


def test_nothing_below_the_core_imports_the_core_back():
    """Below the core: whatever it imports from outside core/, and what those import in turn."""
    below, todo = set(), [t for m, ts in GRAPH.items() if _under(m, ("core",)) for t in ts if not _under(t, ("core",))]
    while todo:
        m = todo.pop()
        if m not in below:
            below.add(m)
            todo.extend(t for t in GRAPH[m] if not _under(t, ("core",)))
    back = sorted((m, t) for m in below for t in GRAPH[m] if _under(t, ("core",)))
    assert not back, f"below the core, importing the core back: {back}"
    above = sorted((m, t) for m in below for t in GRAPH[m] if _door_of(t) or _under(t, (*CLI, "edge", "compose")))
    assert not above, f"below the core, importing a door, the edge or the CLI: {above}"


def test_no_door_imports_another_door_or_the_cli():
    found = set()
    for m, ts in GRAPH.items():
        door = _door_of(m)
        if door is None:
            continue
        for t in ts:
            if (_door_of(t) not in (None, door)) or _under(t, CLI):
                found.add((m, t))
    _check(found, DOOR_IMPORTS_DOOR, "a door importing another door or the CLI")
    # and the composition root and the edge, which every door is built on, import no door
    shared = {(m, t) for m, ts in GRAPH.items() if _under(m, ("compose", "edge")) for t in ts
              if _door_of(t) or _under(t, CLI)}
    assert not shared, f"the composition root or the edge importing a door or the CLI: {sorted(shared)}"


def _cycles() -> list[frozenset]:
    """The strongly connected components of more than one module (Tarjan's, iteratively)."""
    index, low, on, stack, out, counter = {}, {}, set(), [], [], [0]
    for start in GRAPH:
        if start in index:
            continue
        work = [(start, iter(sorted(GRAPH[start])))]
        index[start] = low[start] = counter[0]
        counter[0] += 1
        stack.append(start)
        on.add(start)
        while work:
            v, children = work[-1]
            for w in children:
                if w not in index:
                    index[w] = low[w] = counter[0]
                    counter[0] += 1
                    stack.append(w)
                    on.add(w)
                    work.append((w, iter(sorted(GRAPH[w]))))
                    break
                if w in on:
                    low[v] = min(low[v], index[w])
            else:
                work.pop()
                if work:
                    low[work[-1][0]] = min(low[work[-1][0]], low[v])
                if low[v] == index[v]:
                    component = set()
                    while True:
                        w = stack.pop()
                        on.discard(w)
                        component.add(w)
                        if w == v:
                            break
                    if len(component) > 1:
                        out.append(frozenset(component))
    return out


def test_no_import_cycles():
    """Imports inside functions count too: a lazy import hides a circle from Python, not from the design
    (onvif's faults and soap were one)."""
    assert not _cycles(), f"import cycles: {[sorted(c) for c in _cycles()]}"
