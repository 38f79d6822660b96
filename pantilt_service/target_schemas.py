"""The request and answer bodies of the several-heads commands (spec sections 8 and 12): triangulate, look,
ray. REST's routes and the fleet front (over HTTP and MQTT) both take them, so they live apart from either.
"""

from __future__ import annotations

from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field, field_validator

from .core.commands import Look, Observation, Ray, Triangulate
from .schemas import STEPS, AxisValue, StrictIn, finite_coords, head_ids

MAX_OBSERVATIONS = 16
MAX_HEADS = 32
SIGMA = Field(None, gt=0.0, le=1000.0, allow_inf_nan=False,
              description="the pixel's noise, 1 sigma per coordinate (default: what pixel_source says of it)")
PixelSource = Literal["detection", "click"]
SOURCE = Field(None, description="where the pixel comes from, for the noise assumed without sigma_px: "
                                 "'detection' (1 px, the default) or 'click' (3 px); the calibration's own "
                                 "noise where that is larger")


class ObservationIn(StrictIn):
    head: str = Field(min_length=1, max_length=128)
    pixel: list[float] = Field(min_length=2, max_length=2, description="where the head's image shows the target")
    pan_steps: int | None = STEPS
    tilt_steps: int | None = STEPS
    sigma_px: float | None = SIGMA
    pixel_source: PixelSource | None = SOURCE

    @field_validator("pixel")
    @classmethod
    def _finite(cls, v):
        return finite_coords(v, "pixel coordinates")


class TriangulateIn(StrictIn):
    model_config = ConfigDict(extra="forbid", json_schema_extra={"examples": [
        {"observations": [{"head": "a", "pixel": [640, 480]}, {"head": "b", "pixel": [700, 500]}]},
        {"observations": [{"head": "a", "pixel": [640, 480], "pan_steps": 120, "tilt_steps": -40},
                          {"head": "b", "pixel": [700, 500]}], "sigma_px": 2.0}]})
    observations: list[ObservationIn] = Field(min_length=2, max_length=MAX_OBSERVATIONS,
                                              description="two or more heads' pixels of the same target; "
                                                          "without pan_steps/tilt_steps, the head's current position")
    sigma_px: float | None = SIGMA
    pixel_source: PixelSource | None = SOURCE
    min_angle_deg: float | None = Field(None, gt=0.0, lt=90.0, allow_inf_nan=False,
                                        description="refuse rays crossing at less than this (default 1)")

    def command(self) -> Triangulate:
        return Triangulate(tuple(Observation(o.head, tuple(o.pixel), o.pan_steps, o.tilt_steps, o.sigma_px,
                                             o.pixel_source) for o in self.observations),
                           self.sigma_px, self.min_angle_deg, self.pixel_source)


class ObservationOut(BaseModel):
    head: str
    pixel: list[float]
    pan_steps: int
    tilt_steps: int
    steps_from: str = Field(description="'given' in the request, or the head's 'current' position")
    sigma_from: str = Field(description="how its pixel noise was chosen: 'given' (sigma_px), or the pixel_source "
                                        "assumed ('detection', 'click')")
    calibration: str
    camera_world: list[float] = Field(description="the camera's optical centre then, metres, world frame")


class TriangulationOut(BaseModel):
    world: list[float] = Field(description="metres, world (board) frame")
    covariance: list[list[float]] = Field(description="3x3, m^2: pixel noise and the calibrations' uncertainty")
    residuals_px: list[float] = Field(description="per observation, |observed - predicted| pixels")
    method: str
    std_m: list[float]
    covariance_pixels: list[list[float]]
    covariance_calibration: list[list[float]]
    residuals: list[list[float]]
    chi2: float
    dof: int
    chi2_limit: float
    angle_deg: float = Field(description="the widest angle at which two of the rays cross")
    ranges_m: list[float]
    linear: list[float] = Field(description="the midpoint of the undistorted rays (the start)")
    iterations: int
    heads: list[str]
    sigma_px: list[float]
    calibration_uncertainty: list[str] = Field(description="per observation: 'covariance', 'sigmas' or 'none'")
    observations: list[ObservationOut]


class LookIn(StrictIn):
    model_config = ConfigDict(extra="forbid", json_schema_extra={"examples": [
        {"world": [0.7, 0.5, -0.8], "heads": ["a", "b"]}]})
    world: list[float] = Field(min_length=3, max_length=3, description="metres, world (board) frame")
    heads: list[str] = Field(min_length=1, max_length=MAX_HEADS)
    move: bool = True

    @field_validator("world")
    @classmethod
    def _finite(cls, v):
        return finite_coords(v, "coordinates")

    _names = field_validator("heads")(classmethod(lambda cls, v: head_ids(v)))

    def command(self) -> Look:
        return Look(tuple(self.world), tuple(self.heads), self.move)


class HeadLookOut(BaseModel):
    head: str
    accepted: bool
    superseded: bool = False
    error: str | None = Field(None, description="the refusal's kind, as an error body's 'error'")
    detail: str | None = None
    pan: AxisValue | None = None
    tilt: AxisValue | None = None
    predicted_pixel: list[float | None] | None = None
    error_px: float | None = None
    branch: Any = None
    outside_coverage: bool | None = None
    world: list[float | None] | None = None


class LookOut(BaseModel):
    world: list[float]
    heads: list[HeadLookOut]


class RayIn(StrictIn):
    model_config = ConfigDict(extra="forbid", json_schema_extra={"examples": [
        {"head": "a", "pixel": [640, 480], "heads": ["b"], "near": 0.5, "far": 20}]})
    head: str = Field(min_length=1, max_length=128, description="the head whose image shows the target")
    pixel: list[float] = Field(min_length=2, max_length=2)
    pan_steps: int | None = STEPS
    tilt_steps: int | None = STEPS
    heads: list[str] = Field(min_length=1, max_length=MAX_HEADS, description="the heads to show the ray to")
    near: float = Field(0.5, gt=0.0, le=1e5, allow_inf_nan=False, description="metres from the camera along the ray")
    far: float = Field(20.0, gt=0.0, le=1e5, allow_inf_nan=False)
    samples: int = Field(64, ge=2, le=1000)

    @field_validator("pixel")
    @classmethod
    def _finite(cls, v):
        return finite_coords(v, "pixel coordinates")

    def command(self) -> Ray:
        return Ray(self.head, tuple(self.pixel), tuple(self.heads), self.near, self.far, self.pan_steps,
                   self.tilt_steps, self.samples)


class RayHeadOut(BaseModel):
    head: str
    error: str | None = Field(None, description="the refusal's kind, when this head can't show the ray")
    detail: str | None = None
    pan_steps: int | None = None
    tilt_steps: int | None = None
    camera_world: list[float] | None = None
    aim: list[float] | None = Field(None, description="the point on the ray to centre, to see the whole range")
    curve: list[list[float] | None] | None = Field(
        None, description="the ray in this head's image at its current position, through its distortion (null: not seen)")
    depths: list[float] | None = None


class RayOut(BaseModel):
    head: str
    pan_steps: int
    tilt_steps: int
    origin: list[float]
    direction: list[float]
    near: float
    far: float
    heads: list[RayHeadOut]
