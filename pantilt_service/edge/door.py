"""The door protocol: what the composition root (``pantilt_service/compose.py``) knows of a door.

A door is one way in to the core (REST and its jog socket, ONVIF, MQTT, the fleet front): built
from the core and the configuration, it is started after the core, stopped before it, in the
reverse order of starting, and says how it is (``health``). A door never imports another door or
the CLI; whatever it needs of the edge (host and origin rules, slow-client guards, bug containment,
refusals in its wire form) it gets by being built on ``edge.http``.
"""

from __future__ import annotations

from typing import Protocol, runtime_checkable


@runtime_checkable
class Door(Protocol):
    name: str

    def start(self) -> object:
        """Begin serving; return once the door answers (raise when it can't)."""

    def stop(self) -> None:
        """Stop serving; idempotent, and safe after a failed start."""

    def health(self) -> dict:
        """``{"door": name, "serving": bool, ...}``: what an operator needs to know of it; a door that
        serves but lacks something (MQTT without its broker) adds ``"degraded": "why"``. /healthz shows
        each composed door's, and answers 503 while one is not serving."""

    def banner(self) -> str | None:
        """One line for ``pantilt serve``'s start-up banner: where the door listens and who it lets in
        (None: nothing to add). The banner prints each door's own, so it needs to know none by name."""
