"""Request and response models of the REST API (apart from the domain types).

Degrees at the edge, with steps beside them. Request models forbid unknown
fields and non-finite numbers, so a typo is a 422 naming the field rather
than a silently ignored value.
"""

from __future__ import annotations

from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field, field_validator, model_validator

from .core import commands as C
from .core.errors import ConfigError
from .core.runs.registry import KIND_NAMES

#: the run kinds, as the core's table lists them (core/runs/registry.py)
RunKindName = Literal[KIND_NAMES]

STEPS = Field(default=None, ge=-10_000_000, le=10_000_000)
DEG = Field(default=None, ge=-3600.0, le=3600.0, allow_inf_nan=False)


MAX_UNKNOWN_FIELDS = 8


class StrictIn(BaseModel):
    """A request body: unknown fields and booleans given for numbers are refused, naming the field."""
    model_config = ConfigDict(extra="forbid")

    @model_validator(mode="before")
    @classmethod
    def _no_booleans_for_numbers(cls, data):
        # pydantic takes true for 1 in a number field: a client's bug that would move a head a step
        # (or jog at full stick), so it is refused, naming the field
        if isinstance(data, dict):
            unknown = [k for k in data if k not in cls.model_fields]
            if len(unknown) > MAX_UNKNOWN_FIELDS:   # one error, not one per field (a 1 MB body: 90 000)
                names = ", ".join(repr(str(k)[:40]) for k in unknown[:5])
                raise ValueError(f"{len(unknown)} unknown fields ({names}, ...); this body takes "
                                 f"{', '.join(cls.model_fields)}")
            for k, v in data.items():
                f = cls.model_fields.get(k)
                if f is None or _takes_bool(f.annotation):
                    continue
                if isinstance(v, bool) or (isinstance(v, list) and any(isinstance(x, bool) for x in v)):
                    raise ValueError(f"{k}: {v!r} is a boolean, not a number")
        return data


def axis(deg, steps) -> C.Axis | None:
    """One axis of a request body (its model has checked it gives at most one of the two)."""
    return None if deg is None and steps is None else C.Axis(deg=deg, steps=steps)


def _takes_bool(annotation) -> bool:
    import typing
    return annotation is bool or bool in typing.get_args(annotation)


# -- state ---------------------------------------------------------------------------------------

class AxisValue(BaseModel):
    steps: int | None = Field(description="the unit's own position count")
    deg: float | None = Field(description="degrees, through the active calibration or the nominal resolution")


class ResolutionDeg(BaseModel):
    pan: float | None
    tilt: float | None


class LimitsOut(BaseModel):
    pan_steps: list[int]
    tilt_steps: list[int]
    pan_deg: list[float | None]
    tilt_deg: list[float | None]
    resolution_deg: ResolutionDeg


class VerificationSummary(BaseModel):
    verdict: Literal["ok", "drifted"] | None
    median_px: float | None = Field(description="median pointing error, px (null: checked without the board)")
    max_px: float | None = None
    time: str
    run: str | None
    calibration: str | None
    drift_px: float | None = Field(None, description="the threshold it was judged against, px")
    message: str | None = None
    method: str | None = Field(None, description="board, or board_free when no board was in view")


class ViewSigns(BaseModel):
    pan: Literal[1, -1] = Field(description="the sign of a pan-step change that turns the view right")
    tilt: Literal[1, -1] = Field(description="the sign of a tilt-step change that turns the view up")


class HeadOut(BaseModel):
    model_config = ConfigDict(json_schema_extra={"examples": [{
        "id": "ptu1", "protocol": "flir-ptu", "connected": True, "move_status": "IDLE", "moving": False,
        "position_source": "unit", "error": None, "time": "2026-12-13T10:00:00.000Z", "leased_by": None,
        "pan": {"steps": 195, "deg": 10.02}, "tilt": {"steps": -97, "deg": -4.99},
        "limits": {"pan_steps": [-3090, 3090], "tilt_steps": [-907, 604], "pan_deg": [-158.9, 158.9],
                   "tilt_deg": [-46.65, 31.06], "resolution_deg": {"pan": 0.0514, "tilt": 0.0514}},
        "calibration": "c-17", "degrees_from": "calibration", "view_signs": {"pan": -1, "tilt": 1}}]})
    id: str
    name: str | None = None
    protocol: str
    connected: bool
    move_status: Literal["IDLE", "MOVING", "UNKNOWN"]
    moving: bool
    position_source: Literal["unit", "estimated", "unknown"] = Field(
        description="unit: read from it; estimated: from the commands sent (a unit configured replies = false); "
                    "unknown: after a fault until re-read")
    error: str | None
    time: str
    leased_by: str | None
    pan: AxisValue
    tilt: AxisValue
    limits: LimitsOut | None
    calibration: str | None
    degrees_from: Literal["calibration", "nominal", "none"]
    max_speed_deg_s: float = Field(description="the full-stick speed of the jog channel")
    verification: VerificationSummary | None = Field(
        None, description="the last verification of the active calibration (null: none yet)")
    view_signs: ViewSigns | None = Field(
        None, description="which step directions turn the view right and up, as the image shows them (through "
                          "the active calibration, else the nominal head): what every door's right and up mean")


class ErrorOut(BaseModel):
    detail: str
    error: str


#: the refusals a command route documents (OpenAPI ``responses``), for every door that serves the routes
ERRORS = {404: {"model": ErrorOut}, 409: {"model": ErrorOut}, 422: {"model": ErrorOut},
          503: {"model": ErrorOut}, 504: {"model": ErrorOut}}


# -- moves ---------------------------------------------------------------------------------------

class SpeedIn(StrictIn):
    model_config = ConfigDict(extra="forbid", json_schema_extra={"examples": [{"pan_deg_s": 30.0, "tilt_deg_s": 20.0}]})
    pan_deg_s: float | None = Field(None, gt=0.0, le=1000.0, allow_inf_nan=False)
    tilt_deg_s: float | None = Field(None, gt=0.0, le=1000.0, allow_inf_nan=False)

    @model_validator(mode="after")
    def _some(self):
        if self.pan_deg_s is None and self.tilt_deg_s is None:
            raise ValueError("give pan_deg_s and/or tilt_deg_s")
        return self

    def command(self) -> C.SetSpeed:
        return C.SetSpeed(self.pan_deg_s, self.tilt_deg_s)


class MoveIn(StrictIn):
    """Absolute (default) or relative; per axis degrees or steps, not both; an omitted axis stays."""
    model_config = ConfigDict(extra="forbid", json_schema_extra={"examples": [
        {"pan_deg": 10.0, "tilt_deg": -5.0}, {"pan_steps": 195, "tilt_steps": -97},
        {"pan_deg": 1.0, "relative": True}, {"pan_deg": 10.0, "speed": {"pan_deg_s": 20.0}}]})
    pan_deg: float | None = DEG
    tilt_deg: float | None = DEG
    pan_steps: int | None = STEPS
    tilt_steps: int | None = STEPS
    relative: bool = False
    speed: SpeedIn | None = Field(None, description="degrees per second of this move (and the unit's later ones); "
                                                    "a unit that can't set it (Pelco-D) moves at its own, and the "
                                                    "answer's speed.note says so")

    @model_validator(mode="after")
    def _one_per_axis(self):
        for axis in ("pan", "tilt"):
            if getattr(self, f"{axis}_deg") is not None and getattr(self, f"{axis}_steps") is not None:
                raise ValueError(f"give {axis}_deg or {axis}_steps, not both")
        if all(getattr(self, k) is None for k in ("pan_deg", "tilt_deg", "pan_steps", "tilt_steps")):
            raise ValueError("give at least one of pan_deg, tilt_deg, pan_steps, tilt_steps")
        return self

    def command(self) -> C.Move:
        return C.Move(axis(self.pan_deg, self.pan_steps), axis(self.tilt_deg, self.tilt_steps), relative=self.relative,
                      speed=None if self.speed is None else self.speed.command())


class Target(BaseModel):
    pan: AxisValue
    tilt: AxisValue


class SpeedOut(BaseModel):
    accepted: bool
    pan_steps_s: float | None
    tilt_steps_s: float | None
    note: str | None = Field(None, description="why the unit did not take it (a Pelco-D unit moves at its own speed)")


class ApproachOut(BaseModel):
    """How a move finished from below (the head's ``approach_steps``, a geared head's backlash)."""
    via_steps: list[int | None] | None = Field(None, description="the turn-back below the target it went to first")
    via_deg: list[float | None] | None = Field(None, description="the same in degrees")
    short_steps: list[int] | None = Field(None, description="steps of the approach a lower limit took, per axis")
    note: str | None = None


class MoveOut(BaseModel):
    model_config = ConfigDict(json_schema_extra={"examples": [
        {"accepted": True, "target": {"pan": {"steps": 195, "deg": 10.02}, "tilt": {"steps": -97, "deg": -4.99}}}]})
    accepted: bool
    target: Target
    superseded: bool = False
    speed: SpeedOut | None = Field(None, description="the move's speed as the unit took it (only with a speed)")
    approach: ApproachOut | None = Field(None, description="only when it turned back below its target first, or a "
                                                           "lower limit cut that short")


class VelocityIn(StrictIn):
    model_config = ConfigDict(extra="forbid", json_schema_extra={"examples": [
        {"pan_deg_s": 5.0, "tilt_deg_s": 0.0, "timeout_s": 1.0}]})
    pan_deg_s: float = Field(0.0, ge=-1000.0, le=1000.0, allow_inf_nan=False)
    tilt_deg_s: float = Field(0.0, ge=-1000.0, le=1000.0, allow_inf_nan=False)
    timeout_s: float = Field(1.0, ge=C.DEADMAN_RANGE_S[0], le=C.DEADMAN_RANGE_S[1], allow_inf_nan=False,
                             description="the dead-man: the head stops when no newer velocity command comes in time")


class VelocityOut(BaseModel):
    accepted: bool
    stopped: bool
    pan_steps_s: float
    tilt_steps_s: float
    timeout_s: float


class HaltOut(BaseModel):
    halted: bool


class JogMessage(StrictIn):
    pan: float = Field(0.0, ge=-1.0, le=1.0, allow_inf_nan=False)
    tilt: float = Field(0.0, ge=-1.0, le=1.0, allow_inf_nan=False)
    speed: float = Field(0.5, ge=0.0, le=1.0, allow_inf_nan=False)
    token: str | None = None


# -- presets ---------------------------------------------------------------------------------------

def check_preset_name(v: str) -> str:
    """The core's preset-name rule (``core.commands.check_preset_name``) as a pydantic validator."""
    try:
        return C.check_preset_name(v)
    except ConfigError as e:
        raise ValueError(str(e)) from None


class PresetIn(StrictIn):
    model_config = ConfigDict(extra="forbid", json_schema_extra={"examples": [
        {"name": "door"}, {"name": "gate", "pan_deg": 12.5, "tilt_deg": -3.0}]})
    name: str
    pan_deg: float | None = DEG
    tilt_deg: float | None = DEG
    pan_steps: int | None = STEPS
    tilt_steps: int | None = STEPS

    @field_validator("name")
    @classmethod
    def _name(cls, v: str) -> str:
        return check_preset_name(v)

    @model_validator(mode="after")
    def _one_per_axis(self):
        for axis in ("pan", "tilt"):
            if getattr(self, f"{axis}_deg") is not None and getattr(self, f"{axis}_steps") is not None:
                raise ValueError(f"give {axis}_deg or {axis}_steps, not both")
        return self

    def command(self) -> C.SavePreset:
        return C.SavePreset(self.name, axis(self.pan_deg, self.pan_steps), axis(self.tilt_deg, self.tilt_steps))


class PresetOut(BaseModel):
    name: str
    pan: AxisValue
    tilt: AxisValue
    created: str


# -- pointing --------------------------------------------------------------------------------------

Finite = Field(allow_inf_nan=False, ge=-1e6, le=1e6)


def head_ids(v: list[str]) -> list[str]:
    """``v`` when every head id in it is 1 to 128 characters; else ValueError (a body naming several heads)."""
    for h in v:
        if not 1 <= len(h) <= 128:
            raise ValueError("head ids are 1 to 128 characters")
    return v


def finite_coords(v, what: str = "coordinates"):
    """``v`` (a list of numbers, or None) when every one is finite and of magnitude <= 1e6; else ValueError."""
    if v is not None:
        for x in v:
            if x != x or abs(x) == float("inf") or abs(x) > 1e6:
                raise ValueError(f"{what} must be finite numbers of magnitude <= 1e6")
    return v


class PointIn(StrictIn):
    model_config = ConfigDict(extra="forbid", json_schema_extra={"examples": [
        {"world": [0.7, 0.5, 0.0]}, {"world": [0.7, 0.5, 0.0], "pixel": [400, 300]}]})
    world: list[float] = Field(min_length=3, max_length=3, description="metres, world (board) frame")
    pixel: list[float] | None = Field(None, min_length=2, max_length=2, description="where it should appear")
    move: bool = True

    @field_validator("world", "pixel")
    @classmethod
    def _finite(cls, v):
        return finite_coords(v)


class CenterIn(StrictIn):
    model_config = ConfigDict(extra="forbid", json_schema_extra={"examples": [{"pixel": [900, 300]},
                                                                              {"pixel": [900, 300], "depth": 2.5}]})
    pixel: list[float] = Field(min_length=2, max_length=2)
    depth: float | None = Field(None, gt=0.0, le=1e4, allow_inf_nan=False, description="metres along the ray; without it, where the ray meets the board plane (z = 0)")
    move: bool = True

    @field_validator("pixel")
    @classmethod
    def _finite(cls, v):
        return finite_coords(v, "pixel coordinates")


class PointOut(BaseModel):
    model_config = ConfigDict(json_schema_extra={"examples": [{
        "accepted": True, "pan": {"steps": 195, "deg": 10.02}, "tilt": {"steps": -97, "deg": -4.99},
        "predicted_pixel": [640.0, 480.0], "error_px": 0.01, "branch": 0, "world": [0.7, 0.5, 0.0]}]})
    accepted: bool
    pan: AxisValue
    tilt: AxisValue
    predicted_pixel: list[float | None]
    error_px: float | None
    branch: Any = None
    world: list[float | None] | None = None
    #: the target pixel lies farther out than the calibration's detections reached: the lens
    #: distortion there is extrapolated, so the pixel may be off by more than error_px says
    outside_coverage: bool = False
    #: the move was replaced by a newer move (or a halt) before it was sent (ONVIF: the newest move wins)
    superseded: bool = False
    approach: ApproachOut | None = None   # as MoveOut's


# -- calibrations ----------------------------------------------------------------------------------

class CalibrationStartIn(StrictIn):
    model_config = ConfigDict(extra="forbid", json_schema_extra={"examples": [
        {"pan_range_deg": [-35, 35], "tilt_range_deg": [-22, 22], "stations": 25, "activate": True},
        {"stations": 25, "activate": True, "intrinsics_from": "c-17"}]})
    # None: the default plan (+-40 / +-30 deg, narrowed to the head's limits)
    pan_range_deg: list[float] | None = Field(None, min_length=2, max_length=2)
    tilt_range_deg: list[float] | None = Field(None, min_length=2, max_length=2)
    kind: RunKindName = Field(
        "calibrate", description="calibrate (fit a calibration), verify (check one at 5-9 stations, no fit) or "
                                 "register (re-estimate only where the head's base is, 3-6 stations)")
    stations: int | None = Field(None, ge=3, le=400, description="default 25 (calibrate), 7 (verify: 5..9)")
    activate: bool = False
    calibration: str | None = Field(None, min_length=1, max_length=32, examples=["c-17"],
                                    description="verify: this stored calibration of the head (default: the active one)")
    drift_px: float | None = Field(None, gt=0.0, le=1000.0, allow_inf_nan=False,
                                   description="verify: drifted above this median pointing error (default: the "
                                               "head's verify schedule's drift_px, else 1 px)")
    board_free: bool = Field(False, description="verify: also check the step maps by the rotation between views "
                                                "of the scene (the first such run of a calibration takes a baseline)")
    intrinsics_from: str | None = Field(
        None, min_length=1, max_length=32, examples=["c-17"],
        description="keep K and distortion of this stored calibration of the same head (same image size) "
                    "instead of estimating them from the run's views; after one long calibration (60+ "
                    "stations) this makes later re-calibrations' camera-to-tilt rotation several times "
                    "more precise")

    @field_validator("pan_range_deg", "tilt_range_deg")
    @classmethod
    def _range(cls, v):
        if v is None:
            return v
        for x in v:
            if x != x or abs(x) > 360:
                raise ValueError("range ends must be finite degrees within [-360, 360]")
        if v[0] >= v[1]:
            raise ValueError(f"range [{v[0]}, {v[1]}] is empty or inverted: the first end must be below the second")
        return v


class RunOut(BaseModel):
    model_config = ConfigDict(json_schema_extra={"examples": [{
        "id": "r-3", "head": "ptu1", "state": "running", "progress": 0.4, "error": None, "result": None,
        "calibration": None, "created": "2026-12-13T10:00:00.000Z", "finished": None,
        "params": {"stations": 25}}]})
    id: str
    head: str
    state: Literal["queued", "running", "succeeded", "failed", "cancelled", "interrupted"]
    progress: float
    error: str | None
    result: dict | None
    calibration: str | None
    created: str
    finished: str | None
    params: dict
    kind: RunKindName = "calibrate"
    halted: bool = Field(False, description="a halt ended the run (its state is then cancelled, and its error "
                                            "says what the run was doing)")


class CalibrationRow(BaseModel):
    id: str
    head: str
    created: str
    source: str | None
    rms_px: float | None
    active: bool


class RunRow(BaseModel):
    id: str
    head: str
    state: str
    progress: float
    error: str | None
    calibration: str | None
    created: str
    finished: str | None
    halted: bool = False


class HistoryOut(BaseModel):
    active: str | None
    calibrations: list[CalibrationRow]
    runs: list[RunRow]


class ActivatedOut(BaseModel):
    id: str
    head: str
    active: bool
    result: dict


# -- system ----------------------------------------------------------------------------------------

class FrameOut(BaseModel):
    time: float
    dir: Literal["tx", "rx"]
    hex: str
    text: str


class WhoAmI(BaseModel):
    role: Literal["viewer", "operator", "admin"]
    auth_required: bool
    name: str


class TicketIn(StrictIn):
    model_config = ConfigDict(extra="forbid", json_schema_extra={"examples": [
        {"path": "/api/v1/heads/ptu1/jog"}, {"kind": "events"}]})
    kind: Literal["events", "jog", "snapshot", "stream"] | None = Field(
        None, description="any URL of this kind (without kind or path: events)")
    path: str | None = Field(None, max_length=512, description="this URL's path only (a query is ignored)")


class TicketOut(BaseModel):
    ticket: str = Field(description="use as ?ticket= on the URL it was asked for, once")
    role: Literal["viewer", "operator", "admin"]
    expires_in_s: float
    kind: str | None = Field(None, description="the kind of URL it opens (or null: only path)")
    path: str | None = Field(None, description="the one path it opens (or null: any URL of kind)")


class HealthOut(BaseModel):
    ok: bool
    heads: dict[str, bool]
    database: str
    # each composed door's health (edge/door.py: "serving", and "degraded": why, ...); {} for an app
    # served without the composition root
    doors: dict[str, dict] = {}
    # what is wrong while still answering: a door not serving (then 503), a degraded one (still 200)
    problems: list[str] = []


class AuditOut(BaseModel):
    time: str
    who: str
    head: str | None
    action: str
    detail: Any = None


# -- registrations (POST /registrations on a host and at the fleet front, and its MQTT command) --

MAX_REGISTER_HEADS = 32


class RegistrationsIn(StrictIn):
    heads: list[str] = Field(..., min_length=1, max_length=MAX_REGISTER_HEADS, description="the heads to register")
    stations: int | None = Field(None, description="stations per head, 3 to 6 (default 4)")
    activate: bool = Field(False, description="activate each new calibration when its run succeeds")
    settle_s: float | None = Field(None, ge=0.0, le=10.0, allow_inf_nan=False)
    min_corners: int | None = Field(None, ge=6, le=10000)

    def command(self) -> C.Register:
        return C.Register(tuple(self.heads), self.stations, self.activate, self.settle_s, self.min_corners)


class HeadRegistrationOut(BaseModel):
    head: str
    accepted: bool
    run: RunOut | None = None
    error: str | None = None
    detail: str | None = None


class RegistrationsOut(BaseModel):
    heads: list[HeadRegistrationOut]
