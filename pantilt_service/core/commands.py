"""Typed commands for a head: plain frozen values, no pydantic and no web framework.

An adapter builds one of these from what it parsed and hands it to
:meth:`pantilt_service.core.control.Control.execute` with a :class:`Meta`
saying how it arrived. Each checks its own shape when built (a ``ConfigError``
naming the field), so every door refuses the same malformed command the same way.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from .errors import ConfigError


def _finite(name: str, value) -> None:
    if value is not None and (isinstance(value, bool) or not isinstance(value, (int, float))
                              or not math.isfinite(value)):
        raise ConfigError(f"{name} must be a finite number, not {value!r}", name)


@dataclass(frozen=True)
class Axis:
    """One axis of a target: degrees OR steps (not both); an axis given as None is left alone."""
    deg: float | None = None
    steps: int | None = None

    def __post_init__(self):
        if self.deg is not None and self.steps is not None:
            raise ConfigError("give deg or steps for an axis, not both", "deg")
        if self.deg is None and self.steps is None:
            raise ConfigError("an axis needs deg or steps (leave the axis out to keep it)", "deg")
        _finite("deg", self.deg)
        if self.steps is not None and (isinstance(self.steps, bool) or not isinstance(self.steps, int)):
            raise ConfigError(f"steps must be a whole number, not {self.steps!r}", "steps")


@dataclass(frozen=True)
class Move:
    """Absolute (default) or relative; an omitted axis stays."""
    pan: Axis | None = None
    tilt: Axis | None = None
    relative: bool = False

    def __post_init__(self):
        if self.pan is None and self.tilt is None:
            raise ConfigError("give at least one of pan_deg, tilt_deg, pan_steps, tilt_steps", "pan")


@dataclass(frozen=True)
class Velocity:
    """A continuous move with a dead-man: the head stops ``timeout_s`` after the newest one."""
    pan_deg_s: float = 0.0
    tilt_deg_s: float = 0.0
    timeout_s: float = 1.0

    def __post_init__(self):
        _finite("pan_deg_s", self.pan_deg_s)
        _finite("tilt_deg_s", self.tilt_deg_s)
        _finite("timeout_s", self.timeout_s)
        if not 0 < self.timeout_s <= 10.0:
            raise ConfigError(f"timeout_s must be in (0, 10] seconds, not {self.timeout_s!r}", "timeout_s")


@dataclass(frozen=True)
class Halt:
    reason: str = "halt"


@dataclass(frozen=True)
class Home:
    pass


@dataclass(frozen=True)
class SetSpeed:
    """Top speed of position moves, degrees per second (magnitudes)."""
    pan_deg_s: float | None = None
    tilt_deg_s: float | None = None

    def __post_init__(self):
        _finite("pan_deg_s", self.pan_deg_s)
        _finite("tilt_deg_s", self.tilt_deg_s)
        if self.pan_deg_s is None and self.tilt_deg_s is None:
            raise ConfigError("give pan_deg_s or tilt_deg_s", "pan_deg_s")


@dataclass(frozen=True)
class GotoPreset:
    name: str


@dataclass(frozen=True)
class SavePreset:
    """Save a preset: the given axes, the current position for an axis given as None."""
    name: str
    pan: Axis | None = None
    tilt: Axis | None = None


@dataclass(frozen=True)
class DeletePreset:
    name: str


@dataclass(frozen=True)
class Point:
    """Bring a world point (metres, board frame) to a pixel (default the principal point)."""
    world: tuple[float, float, float]
    pixel: tuple[float, float] | None = None
    move: bool = True

    def __post_init__(self):
        if len(self.world) != 3:
            raise ConfigError("world is three numbers (metres)", "world")
        for v in self.world:
            _finite("world", v)
        if self.pixel is not None:
            if len(self.pixel) != 2:
                raise ConfigError("pixel is two numbers", "pixel")
            for v in self.pixel:
                _finite("pixel", v)


@dataclass(frozen=True)
class Center:
    """Bring what is at a pixel to the image centre.

    ``depth`` None: where the pixel's ray meets the board plane, distortion included.
    """
    pixel: tuple[float, float]
    depth: float | None = None
    move: bool = True

    def __post_init__(self):
        if len(self.pixel) != 2:
            raise ConfigError("pixel is two numbers", "pixel")
        for v in self.pixel:
            _finite("pixel", v)
        _finite("depth", self.depth)
        if self.depth is not None and not self.depth > 0:
            raise ConfigError("depth must be positive metres", "depth")


RUN_KINDS = ("calibrate", "verify")


@dataclass(frozen=True)
class StartRun:
    """Start an automated run; the head is leased to it.

    ``kind``: "calibrate" (fit a calibration) or "verify" (check one, spec section 8: no fit).
    ``intrinsics_from``: a stored calibration id whose K and distortion the run keeps (calibrate).
    ``settle_s`` / ``min_corners``: None for the run's defaults.
    ``calibration``: verify this stored calibration of the head instead of the active one.
    ``drift_px``: verify's threshold (None: the head's verify schedule's, else 1 px).
    ``board_free``: verify also by the rotation between views of the scene (needs a baseline, taken by
    the first such verification of a calibration that says ok).
    """
    kind: str = "calibrate"
    pan_range_deg: tuple | None = None
    tilt_range_deg: tuple | None = None
    stations: int | None = None
    activate: bool = False
    intrinsics_from: str | None = None
    settle_s: float | None = None
    min_corners: int | None = None
    calibration: str | None = None
    drift_px: float | None = None
    board_free: bool = False

    def __post_init__(self):
        if self.kind not in RUN_KINDS:
            raise ConfigError(f"unknown run kind {self.kind!r} (one of {', '.join(RUN_KINDS)})", "kind")
        _finite("drift_px", self.drift_px)
        if self.drift_px is not None and not self.drift_px > 0:
            raise ConfigError(f"drift_px must be a positive number of pixels, not {self.drift_px!r}", "drift_px")
        if self.kind == "verify":
            for key in ("pan_range_deg", "tilt_range_deg", "intrinsics_from"):
                if getattr(self, key) is not None:
                    raise ConfigError(f"{key} is for calibration runs; a verification plans its own stations "
                                      "from the calibration it checks", key)
            if self.activate:
                raise ConfigError("a verification fits nothing, so there is nothing to activate", "activate")
        else:
            for key in ("calibration", "drift_px"):
                if getattr(self, key) is not None:
                    raise ConfigError(f"{key} is for verification runs (\"kind\": \"verify\")", key)
            if self.board_free:
                raise ConfigError("board_free is for verification runs (\"kind\": \"verify\")", "board_free")


@dataclass(frozen=True)
class CancelRun:
    run_id: str


@dataclass(frozen=True)
class Meta:
    """How a command arrived; the core enforces it the same for every door.

    request_id: a second command with the same id for the same head (kept ~10 min / the last
        1000 ids) is refused with ``Duplicate`` and never executed.
    expires_at: Unix seconds; arriving after it is ``Expired``, never executed.
    origin: "rest" | "jog" | "cli" | "onvif" | "mqtt", recorded in the audit log.
    session: a continuous-control session (a jog socket, an ONVIF client's continuous moves):
        the audit log records its first command, not every keep-alive that follows.
    """
    request_id: str | None = None
    expires_at: float | None = None
    origin: str = "rest"
    session: str | None = None


ROLES_BY_COMMAND: dict[type, str] = {
    Move: "operator", Velocity: "operator", Halt: "operator", Home: "operator", SetSpeed: "operator",
    GotoPreset: "operator", SavePreset: "operator", DeletePreset: "operator", Point: "operator",
    Center: "operator", StartRun: "admin", CancelRun: "admin",
}


def required_role(command) -> str:
    """The least role that may give ``command`` (viewer < operator < admin)."""
    try:
        return ROLES_BY_COMMAND[type(command)]
    except KeyError:
        raise ConfigError(f"not a head command: {type(command).__name__}", "command") from None
