"""The core for one head in this process, without a running service: what the CLI drives.

The CLI gets the same rules as every other door (limits intersected with the configured soft
limits, degrees through the same conversions, the same run-start path) by building the same
:class:`~pantilt_service.core.control.Control` over a :class:`Service` for the one head. Its
store is a throw-away SQLite file: the audit and the run's records live as long as the command.
"""

from __future__ import annotations

import contextlib
import dataclasses
import tempfile
from pathlib import Path

from .commands import Meta

CLI_META = Meta(origin="cli")


def cli_principal():
    from pantilt_service.auth import Principal
    return Principal("admin", "cli")


@contextlib.contextmanager
def local_control(config, head_id: str, *, connect_timeout: float = 15.0):
    """``(control, service)`` for ``head_id`` of ``config``, connected; everything closed on exit."""
    from .service import Service
    from pantilt_service.store import Store

    from .control import Control
    head = config.head(head_id)
    with tempfile.TemporaryDirectory(prefix="pantilt-cli-") as tmp:
        store = Store(Path(tmp) / "cli.db")
        # an attended, short-lived command: a head someone else set moving is theirs, not stopped here;
        # nor does it run the head's schedules (the service does)
        head = dataclasses.replace(head, schedules=[])
        service = Service(dataclasses.replace(config, heads=[head]), store, stop_found_moving=False)
        control = Control(service)
        service.start()
        try:
            service.worker(head.id).wait_ready(connect_timeout)
            yield control, service
        finally:
            service.stop()
            control.close()
            store.close()
