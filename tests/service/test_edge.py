"""The design that ends the class of holes: one composition root, doors that follow one protocol and
import neither each other nor the CLI, and the core importing no door.

(The rules of the edge itself, door by door, are tests/mqtt/test_fleet_edge.py and tests/onvif/test_edge.py.)
"""

from __future__ import annotations

import ast
import contextlib
import socket
import threading
from pathlib import Path

import httpx
import pytest

PACKAGE = Path(__file__).resolve().parents[2] / "pantilt_service"

# each door's modules, by the package prefix of their dotted names
DOORS = {
    "rest": ("pantilt_service.app", "pantilt_service.api"),
    "onvif": ("pantilt_service.onvif",),
    "mqtt": ("pantilt_service.mqtt",),
    "fleet": ("pantilt_service.fleet",),
    "rotctld": ("pantilt_service.rotctld",),
    "rtsp": ("pantilt_service.rtsp",),
    "cli": ("pantilt_service.cli", "pantilt_service.commands"),
}
# what the fleet front shares with the MQTT door: the MQTT wire (the client and the topic layout), not the door
SHARED_WIRE = ("pantilt_service.mqtt.client", "pantilt_service.mqtt.topics")


def _module_name(path: Path) -> str:
    parts = path.relative_to(PACKAGE.parent).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def _imports(path: Path) -> set[str]:
    """Every module (and ``module.name`` for ``from module import name``) that ``path`` imports."""
    name = _module_name(path)
    package = name if path.name == "__init__.py" else name.rpartition(".")[0]
    out = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            out.update(a.name for a in node.names)
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                up = package.split(".")
                up = up[:len(up) - node.level + 1]
                base = ".".join(up + ([base] if base else []))
            out.add(base)
            out.update(f"{base}.{a.name}" for a in node.names)
    return out


def _door_of(module: str) -> str | None:
    for door, prefixes in DOORS.items():
        if any(module == p or module.startswith(p + ".") for p in prefixes):
            return door
    return None


def test_no_door_imports_another_door_or_the_cli_and_the_core_and_edge_import_no_door():
    """Before: onvif/server.py imported commands.serve (for bind), the fleet front app.py's middlewares,
    api.deps and api.routes.events."""
    wrong = []
    for path in sorted(PACKAGE.rglob("*.py")):
        module = _module_name(path)
        mine = _door_of(module)
        below = module.startswith(("pantilt_service.core", "pantilt_service.edge"))
        if mine is None and not below:
            continue
        for imported in _imports(path):
            theirs = _door_of(imported)
            if theirs is None or theirs == mine or mine == "cli":   # the CLI composes doors
                continue
            if mine == "fleet" and imported.startswith(SHARED_WIRE):
                continue
            wrong.append(f"{module} imports {imported} ({theirs})")
    assert not wrong, "\n".join(wrong)


@contextlib.asynccontextmanager
async def _failing_startup(app):
    from pantilt_service.core.errors import ConfigError
    raise ConfigError("the door's device is missing", "door.device")
    yield


@pytest.mark.timeout(60)
def test_a_door_that_cannot_start_takes_the_started_doors_and_the_core_down(sim_factory, config_factory, tmp_path):
    """The composition root starts the core, then each door; one that fails to start stops those already
    serving, in reverse, and then the core: nothing is left listening or holding the head's link."""
    from pantilt_service import compose
    from starlette.applications import Starlette

    from pantilt_service.app import rest_door
    from pantilt_service.edge.door import Door
    from pantilt_service.edge.http import HttpDoor, bind
    sim = sim_factory("pelco-d", camera=False)
    config = config_factory([sim])
    core = compose.build_core(config, store_path=tmp_path / "pantilt.db")
    rest = rest_door(core, config, bind("127.0.0.1", 0))
    broken = HttpDoor("broken", Starlette(lifespan=_failing_startup), bind("127.0.0.1", 0), lifespan="on")
    assert isinstance(rest, Door) and isinstance(broken, Door)
    failed = []

    def run():
        try:
            compose.serve(core, [rest, broken], stop=threading.Event())
        except BaseException as e:   # (the thread's outcome, for the assertion below)
            failed.append(e)
    t = threading.Thread(target=run)
    t.start()
    t.join(30)
    assert not t.is_alive() and failed and "did not start" in str(failed[0]), failed
    assert not rest.health()["serving"]
    with pytest.raises(httpx.ConnectError):
        httpx.get(f"{rest.url}/api/v1/healthz", timeout=2)
    assert core.store.health().startswith("error")   # the core was stopped: its database is closed
    with socket.create_connection(("127.0.0.1", int(sim.url.rsplit(":", 1)[1])), timeout=2):
        pass   # the simulator's one serial client was let go, so another may connect
