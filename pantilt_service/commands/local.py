"""The core for one head in this process, without a running server: what the CLI's commands drive.

The CLI is a door like the others: it gets its core from the composition root
(:func:`pantilt_service.compose.build_core`), so it has the service's rules (limits intersected
with the configured soft limits, degrees through the same conversions, the same run-start path,
the same calibration upload) and nothing of its own. What is the CLI's: its store is a throw-away
SQLite file (the audit and the run's records live as long as the command), it drives one head,
runs none of that head's schedules, and leaves a head it finds moving to whoever set it moving.
"""

from __future__ import annotations

import contextlib
import dataclasses
import tempfile
from pathlib import Path

from ..core.commands import Meta

CLI_META = Meta(origin="cli")


def cli_principal():
    from ..auth import Principal
    return Principal("admin", "cli")


@contextlib.contextmanager
def local_core(config, head_id: str, *, connect_timeout: float = 15.0):
    """The composition root's core for ``head_id`` of ``config``, started and connected; stopped on exit."""
    from .. import compose
    head = dataclasses.replace(config.head(head_id), schedules=[])
    with tempfile.TemporaryDirectory(prefix="pantilt-cli-") as tmp:
        core = compose.build_core(dataclasses.replace(config, heads=[head]), store_path=Path(tmp) / "cli.db",
                                  stop_found_moving=False)
        try:
            core.start()
            core.service.worker(head.id).wait_ready(connect_timeout)
            yield core
        finally:
            core.stop()
