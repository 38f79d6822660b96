"""Typed outcomes of head commands; ``as_dict()`` gives the REST API's JSON shape for each."""

from __future__ import annotations

from dataclasses import dataclass, field


def approach_of(sent: dict, angles=None) -> dict | None:
    """What a sent ``approach_to`` says of its approach (outcomes' ``approach``), or None: it went straight;
    ``angles`` (core.angles.Angles) puts the turn-back in degrees beside its steps."""
    out = {k: sent[k] for k in ("via_steps", "short_steps", "note") if k in sent}
    if angles is not None and "via_steps" in out:
        out["via_deg"] = [angles.deg(axis, v) for axis, v in zip(("pan", "tilt"), out["via_steps"])]
    return out or None


@dataclass(frozen=True)
class AxisValue:
    steps: int | None
    deg: float | None

    def as_dict(self) -> dict:
        return {"steps": self.steps, "deg": self.deg}


@dataclass(frozen=True)
class MoveOutcome:
    """Move, Home, GotoPreset: accepted; superseded when a newer move or a halt replaced it before the wire.

    ``speed``: what became of the command's speed (None when it gave none); ``accepted`` False with
    a ``note`` when the unit can't set one (Pelco-D): the move went at the unit's own speed.
    """
    accepted: bool
    superseded: bool
    pan: AxisValue
    tilt: AxisValue
    speed: "SpeedOutcome | None" = None
    #: how it finished from below (the head's approach_steps): {"via_steps"} when it turned back first,
    #: {"short_steps", "note"} when a lower limit cut the approach; None: straight
    approach: dict | None = None

    def as_dict(self) -> dict:
        out = {"accepted": self.accepted, "target": {"pan": self.pan.as_dict(), "tilt": self.tilt.as_dict()}}
        if self.superseded:
            out["superseded"] = True
        if self.speed is not None:
            out["speed"] = self.speed.as_dict()
        if self.approach:
            out["approach"] = dict(self.approach)
        return out


@dataclass(frozen=True)
class VelocityOutcome:
    accepted: bool
    stopped: bool
    pan_steps_s: float
    tilt_steps_s: float
    timeout_s: float
    move_seq: int | None = None     # which move this is: stop_if_newest() stops only while it is the newest

    def as_dict(self) -> dict:
        return {"accepted": self.accepted, "stopped": self.stopped, "pan_steps_s": self.pan_steps_s,
                "tilt_steps_s": self.tilt_steps_s, "timeout_s": self.timeout_s}


@dataclass(frozen=True)
class HaltOutcome:
    halted: bool

    def as_dict(self) -> dict:
        return {"halted": self.halted}


@dataclass(frozen=True)
class SpeedOutcome:
    accepted: bool
    pan_steps_s: float | None
    tilt_steps_s: float | None
    note: str | None = None     # why a move's speed was not applied (the unit can't set one)

    def as_dict(self) -> dict:
        out = {"accepted": self.accepted, "pan_steps_s": self.pan_steps_s, "tilt_steps_s": self.tilt_steps_s}
        if self.note is not None:
            out["note"] = self.note
        return out


@dataclass(frozen=True)
class PresetOutcome:
    name: str
    pan: AxisValue
    tilt: AxisValue
    created: str

    def as_dict(self) -> dict:
        return {"name": self.name, "pan": self.pan.as_dict(), "tilt": self.tilt.as_dict(), "created": self.created}


@dataclass(frozen=True)
class DeletedOutcome:
    name: str

    def as_dict(self) -> dict:
        return {"name": self.name, "deleted": True}


@dataclass(frozen=True)
class PointOutcome:
    """Point, Center, CenterFov.

    ``depth_from``: how far the centred thing was taken to be ("given", "board" plane, or
    "default_depth": the head's ``default_depth_m``; None for Point). ``uncalibrated``: a CenterFov
    without a calibration, turned through the nominal lens ``nominal_fov_deg`` (``world`` and
    ``error_px`` are then None); ``note`` says what that assumed.
    """
    accepted: bool
    superseded: bool
    pan: AxisValue
    tilt: AxisValue
    predicted_pixel: list
    error_px: float | None
    branch: object
    outside_coverage: bool
    world: list | None
    uncalibrated: bool = False
    target_pixel: list | None = None      # where the point was asked to appear (not in the REST shape)
    depth_from: str | None = None
    nominal_fov_deg: tuple[float, float] | None = None
    note: str | None = None
    speed: SpeedOutcome | None = None     # as MoveOutcome's
    approach: dict | None = None          # as MoveOutcome's

    def as_dict(self) -> dict:
        out = {"accepted": self.accepted, "pan": self.pan.as_dict(), "tilt": self.tilt.as_dict(),
               "predicted_pixel": list(self.predicted_pixel), "error_px": self.error_px, "branch": self.branch,
               "outside_coverage": self.outside_coverage, "superseded": self.superseded,
               "world": None if self.world is None else list(self.world)}
        if self.uncalibrated:
            out.update(uncalibrated=True, nominal_fov_deg=list(self.nominal_fov_deg or ()), note=self.note)
        if self.speed is not None:
            out["speed"] = self.speed.as_dict()
        if self.approach:
            out["approach"] = dict(self.approach)
        return out


@dataclass(frozen=True)
class RunOutcome:
    run_id: str
    state: str
    run: dict = field(default_factory=dict, compare=False)   # the RunOut JSON (state as the outcome says)

    def as_dict(self) -> dict:
        return {**self.run, "id": self.run_id, "state": self.state}


@dataclass(frozen=True)
class HeadInfo:
    """What a door needs to describe a head (ONVIF's PTZ spaces, MQTT discovery, the CLI)."""
    id: str
    name: str | None
    protocol: str
    pan_limits_steps: tuple[int, int] | None
    tilt_limits_steps: tuple[int, int] | None
    pan_limits_deg: tuple[float | None, float | None] | None
    tilt_limits_deg: tuple[float | None, float | None] | None
    pan_deg_per_step: float | None
    tilt_deg_per_step: float | None
    max_speed_deg_s: float
    degrees_from: str
    image_size: tuple[int, int] | None      # (width, height): the calibration's, else the camera's last image
    calibration: str | None
    fov_deg: tuple[float, float] | None = None     # the nominal field of view uncalibrated moves assume


@dataclass(frozen=True)
class TriangulationOutcome:
    """A triangulated world point (``calibration.triangulation.Triangulation.as_dict()``) and each
    observation's steps (``steps_from``: "given" or "current")."""
    result: dict
    observations: list

    def as_dict(self) -> dict:
        return {**self.result, "observations": list(self.observations)}


@dataclass(frozen=True)
class HeadLook:
    """One head's part of a Look: its PointOutcome, or why it refused (``error`` a kind, ``detail`` the reason)."""
    head: str
    outcome: PointOutcome | None = None
    error: str | None = None
    detail: str | None = None

    def as_dict(self) -> dict:
        if self.outcome is not None:
            return {"head": self.head, **self.outcome.as_dict(), "error": None}
        return {"head": self.head, "accepted": False, "superseded": False, "error": self.error,
                "detail": self.detail}


@dataclass(frozen=True)
class LookOutcome:
    world: list
    heads: tuple[HeadLook, ...]

    def as_dict(self) -> dict:
        return {"world": list(self.world), "heads": [h.as_dict() for h in self.heads]}


@dataclass(frozen=True)
class RayOutcome:
    """One head's ray (world frame) and, per other head, its image of the ray and where to look along it."""
    head: str
    pan_steps: int
    tilt_steps: int
    origin: list
    direction: list
    near: float
    far: float
    heads: list          # dicts: head, pan_steps, tilt_steps, camera_world, aim, curve, depths | head, error, detail

    def as_dict(self) -> dict:
        return {"head": self.head, "pan_steps": self.pan_steps, "tilt_steps": self.tilt_steps,
                "origin": list(self.origin), "direction": list(self.direction), "near": self.near, "far": self.far,
                "heads": list(self.heads)}


@dataclass(frozen=True)
class TrackOutcome:
    """A track's state (spec section 12): ``GET /heads/{id}/track``'s JSON, also the answer to starting one."""
    view: dict

    def as_dict(self) -> dict:
        return dict(self.view)
