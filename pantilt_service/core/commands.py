"""Typed commands for a head: plain frozen values, no pydantic and no web framework.

An adapter builds one of these from what it parsed and hands it to
:meth:`pantilt_service.core.control.Control.execute` with a :class:`Meta`
saying how it arrived. Each checks its own shape when built (a ``ConfigError``
naming the field), so every door refuses the same malformed command the same way.
"""

from __future__ import annotations

import math
import re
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
class SetSpeed:
    """Top speed of position moves, degrees per second (positive magnitudes); an axis given as None keeps its own.

    The unit keeps it for the moves that follow. Also the ``speed`` of a ``Move``, ``Home``,
    ``GotoPreset`` or ``CenterFov``: set just before that move, through the same queue.
    """
    pan_deg_s: float | None = None
    tilt_deg_s: float | None = None

    def __post_init__(self):
        _finite("pan_deg_s", self.pan_deg_s)
        _finite("tilt_deg_s", self.tilt_deg_s)
        if self.pan_deg_s is None and self.tilt_deg_s is None:
            raise ConfigError("give pan_deg_s or tilt_deg_s", "pan_deg_s")
        for name in ("pan_deg_s", "tilt_deg_s"):
            v = getattr(self, name)
            if v is not None and not v > 0:
                raise ConfigError(f"{name} is a speed: a positive number of degrees per second, not {v!r}", name)


def _speed(value) -> None:
    if value is not None and not isinstance(value, SetSpeed):
        raise ConfigError(f"speed must be a SetSpeed (degrees per second per axis) or None, not {value!r}", "speed")


@dataclass(frozen=True)
class Move:
    """Absolute (default) or relative; an omitted axis stays.

    ``speed``: the position-move speed to set first (see :class:`SetSpeed`); None moves at the
    unit's current one. A unit that can't set it (Pelco-D) moves anyway, and the outcome says so.
    """
    pan: Axis | None = None
    tilt: Axis | None = None
    relative: bool = False
    speed: SetSpeed | None = None

    def __post_init__(self):
        if self.pan is None and self.tilt is None:
            raise ConfigError("give at least one of pan_deg, tilt_deg, pan_steps, tilt_steps", "pan")
        _speed(self.speed)


#: a continuous move's dead-man, seconds (inclusive): shorter than a network hiccup would stop a jog that
#: is fine, longer lets a head run on after its client is gone
DEADMAN_RANGE_S = (0.1, 10.0)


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
        lo, hi = DEADMAN_RANGE_S
        if not lo <= self.timeout_s <= hi:
            raise ConfigError(f"the dead-man timeout_s is {lo:g} to {hi:g} seconds, not {self.timeout_s!r}",
                              "timeout_s")


@dataclass(frozen=True)
class Halt:
    reason: str = "halt"


@dataclass(frozen=True)
class Home:
    speed: SetSpeed | None = None       # as Move's

    def __post_init__(self):
        _speed(self.speed)


# -- presets ---------------------------------------------------------------------------------------

MAX_PRESETS = 100          # per head
MAX_PRESET_NAME = 64       # characters
PRESET_NAME = re.compile(r"[A-Za-z0-9](?:[A-Za-z0-9 _.\-]{0,62}[A-Za-z0-9_.\-])?")


def check_preset_name(name) -> str:
    """The name a new preset may be saved under, as typed ("door\\n" or " door" would be a second preset
    beside "door"); a ConfigError saying what is wrong with it otherwise."""
    if not isinstance(name, str):
        raise ConfigError(f"a preset name is text, not {type(name).__name__}", "name")
    if PRESET_NAME.fullmatch(name):   # fullmatch: "$" would also match before a trailing newline
        return name
    if not name.strip():
        raise ConfigError("a preset needs a name (it is blank)", "name")
    if len(name) > MAX_PRESET_NAME:
        raise ConfigError(f"a preset name is at most {MAX_PRESET_NAME} characters; this one has {len(name)}", "name")
    bad = next((c for c in name if ord(c) < 32 or 127 <= ord(c) < 160), None)
    if bad is not None:
        raise ConfigError(f"a preset name must not contain control characters (it has U+{ord(bad):04X})", "name")
    if name != name.strip():
        raise ConfigError("a preset name must not start or end with whitespace", "name")
    raise ConfigError(f"a preset name is letters, digits, space, '_', '.', '-', starting with a letter or digit "
                      f"(not {name[:80]!r})", "name")


def _stored_name(name) -> None:
    """Going to or deleting a preset takes any name one is stored under, even one the rule now refuses."""
    if not isinstance(name, str) or not name:
        raise ConfigError("name the preset", "name")


@dataclass(frozen=True)
class GotoPreset:
    name: str
    speed: SetSpeed | None = None       # as Move's

    def __post_init__(self):
        _stored_name(self.name)
        _speed(self.speed)


@dataclass(frozen=True)
class SavePreset:
    """Save a preset: the given axes, the current position for an axis given as None.

    At most :data:`MAX_PRESETS` per head; a new one's name passes :func:`check_preset_name`.
    """
    name: str
    pan: Axis | None = None
    tilt: Axis | None = None

    def __post_init__(self):
        check_preset_name(self.name)


@dataclass(frozen=True)
class DeletePreset:
    name: str

    def __post_init__(self):
        _stored_name(self.name)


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
    """Bring what is at a pixel to the image centre (needs an active calibration).

    ``depth`` None: where the pixel's ray meets the board plane (distortion included), else
    ``default_depth_m`` along the ray (``heads.default_depth_m``: a ray that never meets the plane).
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


@dataclass(frozen=True)
class CenterFov:
    """Bring the image point (x, y) to the image centre; x, y in -1..1 across the image, x right, y up
    (ONVIF's ``TranslationSpaceFov``: pixel u = (x + 1) / 2 * width, v = (1 - y) / 2 * height).

    With an active calibration it is :class:`Center` at that pixel of the calibration's image size
    (the same depth rule). Without one, the head turns by the angles a nominal lens puts the
    point at (:mod:`pantilt_service.core.nominal`), and the outcome says ``uncalibrated``.
    ``speed``: as Move's.
    """
    x: float
    y: float
    depth: float | None = None
    move: bool = True
    speed: SetSpeed | None = None

    def __post_init__(self):
        for name in ("x", "y"):
            v = getattr(self, name)
            _finite(name, v)
            if v is None or not -1.0 <= v <= 1.0:
                raise ConfigError(f"{name} {v!r} is outside -1..1 (the image)", name)
        _finite("depth", self.depth)
        if self.depth is not None and not self.depth > 0:
            raise ConfigError("depth must be positive metres", "depth")
        _speed(self.speed)


#: "verify": check the active calibration (core/runs/verify.py); "register": re-estimate only its
#: T_base_world (core/runs/register.py)
RUN_KINDS = ("calibrate", "verify", "register")


@dataclass(frozen=True)
class StartRun:
    """Start an automated run; the head is leased to it.

    ``kind``: "calibrate" (fit a calibration), "verify" (check one, spec section 8: no fit) or "register"
    (re-tie a moved head: only T_base_world is re-estimated, everything else kept).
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
            raise ConfigError(f"unknown run kind {self.kind!r} (one of {', '.join(map(repr, RUN_KINDS))})", "kind")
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
        if self.kind == "register":
            from calibration.registration import check_station_count
            check_station_count(self.stations)


@dataclass(frozen=True)
class CancelRun:
    run_id: str


@dataclass(frozen=True)
class Observation:
    """One head's pixel of a target, seen at ``pan_steps``/``tilt_steps`` (None: where the head is now).

    ``sigma_px``: the pixel's per-coordinate noise (None: the command's, else what ``pixel_source``
    says of it, "detection" or "click": ``calibration.head_views.PIXEL_NOISE_PX``).
    """
    head: str
    pixel: tuple[float, float]
    pan_steps: int | None = None
    tilt_steps: int | None = None
    sigma_px: float | None = None
    pixel_source: str | None = None

    def __post_init__(self):
        if not isinstance(self.head, str) or not self.head:
            raise ConfigError("an observation names its head", "head")
        if len(self.pixel) != 2:
            raise ConfigError("pixel is two numbers", "pixel")
        for v in self.pixel:
            _finite("pixel", v)
        if (self.pan_steps is None) != (self.tilt_steps is None):
            raise ConfigError(f"head {self.head}: give both pan_steps and tilt_steps, or neither (the head's "
                              "current position)", "pan_steps")
        for name in ("pan_steps", "tilt_steps"):
            v = getattr(self, name)
            if v is not None and (isinstance(v, bool) or not isinstance(v, int)):
                raise ConfigError(f"{name} must be a whole number, not {v!r}", name)
        _sigma(self.sigma_px)
        _pixel_source(self.pixel_source)


def _pixel_source(v) -> None:
    from calibration.head_views import PIXEL_NOISE_PX
    if v is not None and v not in PIXEL_NOISE_PX:
        raise ConfigError(f"pixel_source must be one of {', '.join(sorted(PIXEL_NOISE_PX))}, not {v!r}",
                          "pixel_source")


def _sigma(v) -> None:
    _finite("sigma_px", v)
    if v is not None and not v > 0:
        raise ConfigError(f"sigma_px must be a positive number of pixels, not {v!r}", "sigma_px")


@dataclass(frozen=True)
class Triangulate:
    """The world point two or more heads see at their pixels (no head moves).

    ``min_angle_deg``: refuse rays crossing at less than this (None: the default, 1 degree).
    """
    observations: tuple[Observation, ...]
    sigma_px: float | None = None
    min_angle_deg: float | None = None
    pixel_source: str | None = None     # every observation's, unless it names its own

    def __post_init__(self):
        if len(self.observations) < 2:
            raise ConfigError(f"triangulation needs observations from two or more heads, got "
                              f"{len(self.observations)}", "observations")
        _sigma(self.sigma_px)
        _pixel_source(self.pixel_source)
        _finite("min_angle_deg", self.min_angle_deg)
        if self.min_angle_deg is not None and not 0 < self.min_angle_deg < 90:
            raise ConfigError(f"min_angle_deg must be in (0, 90) degrees, not {self.min_angle_deg!r}",
                              "min_angle_deg")


@dataclass(frozen=True)
class Look:
    """Every named head centres the world point (as ``Point`` each, in parallel)."""
    world: tuple[float, float, float]
    heads: tuple[str, ...]
    move: bool = True

    def __post_init__(self):
        Point(tuple(self.world))          # the same checks of the point
        if not self.heads:
            raise ConfigError("name one or more heads to look", "heads")
        if len(set(self.heads)) != len(self.heads):
            dup = sorted({h for h in self.heads if self.heads.count(h) > 1})
            raise ConfigError(f"head {dup[0]} is named twice", "heads")


@dataclass(frozen=True)
class Ray:
    """Where other heads see one head's pixel: its ray from ``near`` to ``far`` metres, as a curve in each
    of ``heads``' images at their current positions, and the point on it each should centre (no head moves).

    ``pan_steps``/``tilt_steps``: where ``head`` was when its image was taken (None: where it is now).
    """
    head: str
    pixel: tuple[float, float]
    heads: tuple[str, ...]
    near: float = 0.5
    far: float = 20.0
    pan_steps: int | None = None
    tilt_steps: int | None = None
    samples: int = 64

    def __post_init__(self):
        Observation(self.head, tuple(self.pixel), self.pan_steps, self.tilt_steps)   # the same checks
        _finite("near", self.near)
        _finite("far", self.far)
        if not 0 < self.near < self.far:
            raise ConfigError(f"the working range must be 0 < near < far metres, not near={self.near!r}, "
                              f"far={self.far!r}", "near")
        if isinstance(self.samples, bool) or not isinstance(self.samples, int) or not 2 <= self.samples <= 1000:
            raise ConfigError(f"samples must be a whole number from 2 to 1000, not {self.samples!r}", "samples")
        if len(set(self.heads)) != len(self.heads):
            raise ConfigError("a head is named twice", "heads")


def _pixel(name: str, v) -> None:
    if not (isinstance(v, (tuple, list)) and len(v) == 2):
        raise ConfigError(f"{name} must be [u, v] pixels, not {v!r}", name)
    for x in v:
        _finite(name, x)
        if abs(x) > 1e6:
            raise ConfigError(f"{name} must be pixels of magnitude <= 1e6, not {v!r}", name)


TRACK_SOURCES = ("marker", "external", "pixel")


@dataclass(frozen=True)
class Track:
    """Follow a moving target (spec section 12): ArUco marker ``marker`` found in the head's own frames
    (``source="marker"``), or the detections posted for it (``source="external"``, :class:`TrackDetection`);
    ``source="pixel"``: what is at ``pixel`` (``size_px`` across) of the current frame, followed by its appearance.

    ``hold_pixel``: where in the image to keep it (None: the principal point); ``lost_after_s``: with no
    detection for this long (lost: held, then searched for) the track ends ``stopped`` with the head at rest.
    Any newer move or a halt ends it.
    """
    source: str = "marker"
    marker: int | None = None
    hold_pixel: tuple[float, float] | None = None
    lost_after_s: float = 3.0
    pixel: tuple[float, float] | None = None
    size_px: float = 64.0

    def __post_init__(self):
        if self.source not in TRACK_SOURCES:
            raise ConfigError(f"a track's target is a marker ({{\"marker\": 7}}), a clicked region "
                              f"({{\"pixel\": [u, v], \"size_px\": 64}}) or \"external\", not {self.source!r}", "target")
        if self.source == "marker":
            if isinstance(self.marker, bool) or not isinstance(self.marker, int) or not 0 <= self.marker < 1000:
                raise ConfigError(f"marker must be an ArUco marker id (a whole number 0..999), not {self.marker!r}",
                                  "marker")
        elif self.marker is not None:
            raise ConfigError(f"a{'n external' if self.source == 'external' else ' pixel'} target has no marker id",
                              "marker")
        if self.source == "pixel":
            _pixel("pixel", self.pixel)
            _finite("size_px", self.size_px)
            if not 0 < self.size_px <= 2000:
                raise ConfigError(f"size_px must be in (0, 2000] pixels, not {self.size_px!r}", "size_px")
        if self.hold_pixel is not None:
            _pixel("hold_pixel", self.hold_pixel)
        _finite("lost_after_s", self.lost_after_s)
        if not 0.2 <= self.lost_after_s <= 60:
            raise ConfigError(f"lost_after_s must be in [0.2, 60] seconds, not {self.lost_after_s!r}", "lost_after_s")


@dataclass(frozen=True)
class StopTrack:
    """End the head's track; the head comes to rest (unless a newer move from elsewhere moves it)."""


@dataclass(frozen=True)
class TrackDetection:
    """Where an external detector saw the target: ``pixel`` (or the centre of ``box`` [x0, y0, x1, y1]) in the
    frame exposed at ``time`` (Unix seconds)."""
    time: float
    pixel: tuple[float, float] | None = None
    box: tuple[float, float, float, float] | None = None

    def __post_init__(self):
        _finite("time", self.time)
        if self.time is None or self.time <= 0:
            raise ConfigError(f"time must be the frame's exposure, Unix seconds, not {self.time!r}", "time")
        if (self.pixel is None) == (self.box is None):
            raise ConfigError("give the target's pixel or its box, one of them", "pixel")
        if self.pixel is not None:
            _pixel("pixel", self.pixel)
        if self.box is not None:
            if not (isinstance(self.box, (tuple, list)) and len(self.box) == 4):
                raise ConfigError(f"box must be [x0, y0, x1, y1] pixels, not {self.box!r}", "box")
            _pixel("box", self.box[:2])
            _pixel("box", self.box[2:])
            if not (self.box[0] < self.box[2] and self.box[1] < self.box[3]):
                raise ConfigError(f"box must have x0 < x1 and y0 < y1, not {self.box!r}", "box")

    @property
    def centre(self) -> tuple[float, float]:
        if self.pixel is not None:
            return float(self.pixel[0]), float(self.pixel[1])
        x0, y0, x1, y1 = self.box
        return (x0 + x1) / 2.0, (y0 + y1) / 2.0


@dataclass(frozen=True)
class TrackTogether:
    """Several heads follow one target in the world (spec section 12, ``POST /targets/track``): wherever two or
    more of them see ``target`` (a :class:`Track`'s source, hold pixel and lost_after_s) it is triangulated, and
    every named head, also one that doesn't see it, follows the filtered world point."""
    heads: tuple[str, ...]
    target: Track

    def __post_init__(self):
        if not isinstance(self.target, Track):
            raise ConfigError("a several-heads track names its target as one head's track does", "target")
        if self.target.source == "pixel":
            raise ConfigError("a clicked region is one head's image: several heads follow a marker or an "
                              "\"external\" target", "target")
        if len(self.heads) < 2:
            raise ConfigError(f"several heads follow one target: name two or more, not {len(self.heads)}", "heads")
        if len(set(self.heads)) != len(self.heads):
            dup = sorted({h for h in self.heads if self.heads.count(h) > 1})
            raise ConfigError(f"head {dup[0]} is named twice", "heads")


@dataclass(frozen=True)
class StopTrackTogether:
    """End the several-heads track; its heads come to rest (unless a newer move from elsewhere moves one)."""


@dataclass(frozen=True)
class TrackTogetherDetection:
    """An external detector's sighting of the several-heads track's target in ``head``'s frame."""
    head: str
    detection: TrackDetection

    def __post_init__(self):
        if not isinstance(self.head, str) or not self.head:
            raise ConfigError("a detection names the head whose frame it is from", "head")


#: commands that name their heads inside (``Control.execute(None, command, ...)``)
@dataclass(frozen=True)
class Register:
    """A registration run (``StartRun(kind="register")``) on each named head, started together."""
    heads: tuple[str, ...]
    stations: int | None = None
    activate: bool = False
    settle_s: float | None = None
    min_corners: int | None = None

    def __post_init__(self):
        if not self.heads:
            raise ConfigError("name one or more heads to register", "heads")
        if len(set(self.heads)) != len(self.heads):
            dup = sorted({h for h in self.heads if self.heads.count(h) > 1})
            raise ConfigError(f"head {dup[0]} is named twice", "heads")
        self.run()   # the same checks as one head's

    def run(self) -> StartRun:
        return StartRun(kind="register", stations=self.stations, activate=self.activate, settle_s=self.settle_s,
                        min_corners=self.min_corners)


#: the several-heads track's commands (``core/track_together.py``)
TOGETHER = (TrackTogether, StopTrackTogether, TrackTogetherDetection)
MULTI_HEAD = (Triangulate, Look, Ray, Register,
              TrackTogether, StopTrackTogether, TrackTogetherDetection)


@dataclass(frozen=True)
class Meta:
    """How a command arrived; the core enforces it the same for every door.

    request_id: a second command with the same id for the same head (kept ~10 min / the last
        1000 ids) is refused with ``Duplicate`` and never executed.
    expires_at: Unix seconds; arriving after it is ``Expired``, never executed.
    origin: "rest" | "jog" | "cli" | "onvif" | "mqtt", recorded in the audit log.
    session: a continuous-control session (a jog socket, an ONVIF client's continuous moves):
        the audit log records its first command, not every keep-alive that follows.
    halt_count: the head's ``Control.halt_count`` when the command reached its door, for a door
        that queues commands before it calls ``execute`` (MQTT's per-head lanes): a halt since then
        voids it (``Superseded``, never executed), as it voids the moves already queued in the core.
    """
    request_id: str | None = None
    expires_at: float | None = None
    origin: str = "rest"
    session: str | None = None
    halt_count: int | None = None


ROLES_BY_COMMAND: dict[type, str] = {
    Move: "operator", Velocity: "operator", Halt: "operator", Home: "operator", SetSpeed: "operator",
    GotoPreset: "operator", SavePreset: "operator", DeletePreset: "operator", Point: "operator",
    Center: "operator", CenterFov: "operator", StartRun: "admin", CancelRun: "admin", Triangulate: "viewer",
    Look: "operator", Ray: "viewer", Register: "admin", Track: "operator", StopTrack: "operator",
    TrackDetection: "operator", TrackTogether: "operator", StopTrackTogether: "operator",
    TrackTogetherDetection: "operator",
}


def required_role(command) -> str:
    """The least role that may give ``command`` (or a command of that class): viewer < operator < admin."""
    cls = command if isinstance(command, type) else type(command)
    try:
        return ROLES_BY_COMMAND[cls]
    except KeyError:
        raise ConfigError(f"not a head command: {cls.__name__}", "command") from None
