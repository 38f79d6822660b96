"""The design that ends the class of holes: one composition root and doors that follow one protocol
(the import rules, that no door imports another or the CLI and the core none, are tests/service/test_imports.py).

(The rules of the edge itself, door by door, are tests/mqtt/test_fleet_edge.py and tests/onvif/test_edge.py.)
"""

from __future__ import annotations

import contextlib
import socket
import threading

import httpx
import pytest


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
