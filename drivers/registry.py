"""The table of protocols and the one factory that builds a unit from a head's configuration.

Adding a protocol means one module with a ``PanTiltUnit`` subclass
and one row here. Unit classes are imported on first use, so this module (and
everything that imports it) loads even where a protocol's package is broken
or missing.
"""

from __future__ import annotations

import importlib
from collections.abc import Mapping

from .errors import ConfigError
from .transport import shared_transport
from .unit import PanTiltUnit


class _LazyProtocols(Mapping):
    """``{"flir-ptu": FlirPtuUnit, ...}`` whose values are imported when first looked up."""

    _paths = {
        "flir-ptu": "drivers.flir_ptu.unit:FlirPtuUnit",
        "pelco-d": "drivers.pelco_d.unit:PelcoDUnit",
        "visca": "drivers.visca.unit:ViscaUnit",
    }

    def __init__(self):
        self._cache: dict[str, type] = {}

    def __getitem__(self, name: str) -> type:
        if name not in self._cache:
            module, _, cls = self._paths[name].partition(":")
            self._cache[name] = getattr(importlib.import_module(module), cls)
        return self._cache[name]

    def __iter__(self):
        return iter(self._paths)

    def __len__(self) -> int:
        return len(self._paths)

    def __contains__(self, name) -> bool:
        return name in self._paths


PROTOCOLS: Mapping[str, type] = _LazyProtocols()

# The protocols whose units carry an address on a shared bus (Pelco-D RS-485, a VISCA daisy chain) ...
_ADDRESSED = {"pelco-d", "visca"}
# ... and those whose units can't report their limits (the configuration's ``limits`` stand in).
_REPORTS_NO_LIMITS = {"pelco-d", "visca"}


def unit_class(protocol: str) -> type:
    """The ``PanTiltUnit`` subclass for ``protocol`` (``ConfigError`` naming ``protocol`` when unknown)."""
    if not isinstance(protocol, str) or protocol not in PROTOCOLS:
        raise ConfigError(f"unknown protocol {protocol!r}; known: {', '.join(sorted(PROTOCOLS))}", "protocol")
    return PROTOCOLS[protocol]


def unit_options(protocol: str, table, where: str = "options") -> dict:
    """A configuration's ``[heads.options]`` for ``protocol`` as the unit's constructor keywords.

    ``ConfigError`` naming ``where.key``: an unknown key (with the keys the protocol
    takes) or a value that makes no sense, so a configuration is refused when it is
    loaded, not when its head is first opened.
    """
    return unit_class(protocol).parse_options(table, where)


def _configured_limits(soft) -> dict[str, tuple[int, int]]:
    """The configuration's ``limits`` table (pan_steps / tilt_steps) as ``{"pan": (lo, hi), ...}``."""
    given = {}
    if soft is None:
        return given
    for axis in ("pan", "tilt"):
        key = f"{axis}_steps"
        v = soft.get(key) if isinstance(soft, Mapping) else getattr(soft, key, None)
        if v is not None:
            given[axis] = tuple(v)
    return given


def open_unit(head_config, *, open: bool = False, **options) -> PanTiltUnit:
    """A unit for one configured head: any object with ``.protocol``, ``.port``, ``.baudrate``, ``.address``
    (and optionally ``.timeout``, ``.parity``, ``.options``); a mapping with those keys works too.

    The port comes from :func:`drivers.transport.shared_transport`, so heads at
    different addresses on one RS-485 bus share it. The unit is returned
    unopened (call ``.open()``, or pass ``open=True``). The configuration's
    ``options`` table (spec section 7, :func:`unit_options`) and then ``options``
    given here (which win) go to the unit's constructor.
    """
    get = (lambda k, d=None: head_config.get(k, d)) if isinstance(head_config, Mapping) else \
          (lambda k, d=None: getattr(head_config, k, d))
    cls = unit_class(get("protocol"))
    configured = get("options")
    if configured:
        options = {**cls.parse_options(configured, "options"), **options}
    port = get("port")
    if not isinstance(port, str) or not port:
        raise ConfigError(f"port must be a pyserial URL or device path, not {port!r}", "port")
    kw = {"baudrate": get("baudrate", 9600) or 9600}
    if get("timeout") is not None:
        kw["timeout"] = get("timeout")
    if get("parity") is not None:
        kw["parity"] = get("parity")
    transport = shared_transport(port, **kw)
    address = get("address")
    soft = get("limits")
    given = _configured_limits(soft)
    if get("protocol") in _REPORTS_NO_LIMITS and "limits" not in options and given:
        # a unit that can't report its limits takes the configuration's (pan_steps / tilt_steps)
        options["limits"] = given
    if options.get("user_limits") is True and given:
        # a unit that keeps limits of its own is given the configuration's, so it refuses what the service would
        options["user_limits"] = given
    if get("protocol") in _ADDRESSED:
        # heads on one bus share the first one's port (and its timeout): each keeps its own reply timeout
        if get("timeout") is not None:
            options.setdefault("timeout", get("timeout"))
        unit = cls(transport, address=1 if address is None else address, **options)
    else:
        # the configuration's address is a Pelco-D notion; FLIR's own multi-drop
        # addressing is the unit's option, not inferred from a default of 1
        unit = cls(transport, **options)
    if open:
        unit.open()
    return unit
