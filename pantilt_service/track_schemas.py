"""Request and response bodies of the track routes (spec section 12), read by REST and MQTT alike (beside
``schemas.py``, so that neither door imports the other); the rules are the core's (``core/commands.py``)."""

from __future__ import annotations

from typing import Literal, Union

from pydantic import BaseModel, Field, field_validator

from .core.commands import Track, TrackDetection, TrackTogether, TrackTogetherDetection
from .schemas import StrictIn, finite_coords, head_ids

PIXEL = Field(min_length=2, max_length=2, description="[u, v] pixels")


def _finite(v):
    return finite_coords(v, "pixel coordinates")


class MarkerTarget(StrictIn):
    marker: int = Field(ge=0, le=999, description="the ArUco marker's id, in the head's heads.track_dictionary")


class PixelTarget(StrictIn):
    pixel: list[float] = PIXEL
    size_px: float = Field(64.0, gt=0, le=2000, allow_inf_nan=False)

    _finite = field_validator("pixel")(classmethod(lambda cls, v: _finite(v)))


class TrackIn(StrictIn):
    target: Union[MarkerTarget, PixelTarget, Literal["external"]] = Field(
        description='{"marker": 7}: the service finds ArUco marker 7 in the head\'s frames; "external": '
                    'positions come as POST .../track/detections; {"pixel": [u, v], "size_px": 64}: what is in that '
                    'square of the current frame, followed by its appearance')
    hold_pixel: list[float] | None = Field(None, min_length=2, max_length=2,
                                           description="where in the image to keep it (default: the principal point)")
    lost_after_s: float = Field(3.0, ge=0.2, le=60.0, allow_inf_nan=False,
                                description="with no detection for this long the track (lost, then searching) ends "
                                            "'stopped', the head at rest")

    _finite = field_validator("hold_pixel")(classmethod(lambda cls, v: _finite(v)))

    def command(self) -> Track:
        hold = None if self.hold_pixel is None else tuple(self.hold_pixel)
        if isinstance(self.target, PixelTarget):
            return Track(source="pixel", pixel=tuple(self.target.pixel), size_px=self.target.size_px, hold_pixel=hold,
                         lost_after_s=self.lost_after_s)
        if self.target == "external":
            return Track(source="external", hold_pixel=hold, lost_after_s=self.lost_after_s)
        return Track(source="marker", marker=self.target.marker, hold_pixel=hold, lost_after_s=self.lost_after_s)


class DetectionIn(StrictIn):
    time: float = Field(gt=0, allow_inf_nan=False, description="the frame's exposure, Unix seconds")
    pixel: list[float] | None = Field(None, min_length=2, max_length=2, description="where the target was")
    box: list[float] | None = Field(None, min_length=4, max_length=4, description="[x0, y0, x1, y1]: its box")

    _finite = field_validator("pixel", "box")(classmethod(lambda cls, v: _finite(v)))

    def command(self) -> TrackDetection:
        return TrackDetection(time=self.time, pixel=None if self.pixel is None else tuple(self.pixel),
                              box=None if self.box is None else tuple(self.box))


class Rates(BaseModel):
    pan: float
    tilt: float


class TrackOut(BaseModel):
    id: str
    head: str
    state: Literal["acquiring", "tracking", "lost", "stopped"]
    pixel: list[float] | None = Field(description="where the target was last seen, while it is being seen")
    error_px: float | None = Field(description="its distance from the hold pixel then")
    rate_deg_s: Rates = Field(description="the head's commanded rate")
    since: str = Field(description="when the state began")
    source: Literal["marker", "external", "pixel"]
    marker: int | None
    hold_pixel: list[float] | None
    model: Literal["calibration", "nominal"] | None = Field(
        description="whose geometry turns pixels into bearings: the active calibration, or the nominal lens")
    note: str | None
    latency_ms: float | None = Field(description="from a frame's exposure to its detection reaching the tracker")
    detections: int
    reason: str | None = Field(description="why the track ended")
    confidence: float | None = Field(None, description="a clicked region's: how sure its last frame's finding "
                                                       "was (0: not found there), 0 to 1; null for other sources")
    lost_phase: Literal["hold", "search"] | None = Field(
        None, description="while 'lost' (and in the 'stopped' that ends a search): 'hold', the head at rest "
                          "where the target was lost; then 'search', following its predicted path")


class MarkerSeen(BaseModel):
    id: int
    center: list[float] = Field(description="[u, v] pixels")
    corners: list[list[float]] = Field(description="its four corners, [u, v] pixels, in ArUco's order")


class MarkersOut(BaseModel):
    head: str
    dictionary: str = Field(description="the head's heads.track_dictionary")
    image_size: list[int] = Field(description="[width, height] of the frame they were found in")
    age_s: float = Field(description="how long ago that frame's read began")
    markers: list[MarkerSeen]


class TrackTogetherIn(TrackIn):
    """``POST /targets/track``: one head's track body, and the heads that follow the target together."""
    heads: list[str] = Field(min_length=2, max_length=32, description="the heads that follow it, two or more: "
                                                                      "those that see it triangulate it")

    _names = field_validator("heads")(classmethod(lambda cls, v: head_ids(v)))

    def command(self) -> TrackTogether:
        return TrackTogether(tuple(self.heads), super().command())


class TogetherDetectionIn(DetectionIn):
    head: str = Field(min_length=1, max_length=128, description="the head whose frame the detection is from")

    def command(self) -> TrackTogetherDetection:
        return TrackTogetherDetection(self.head, super().command())


class FollowerOut(TrackOut):
    sees: bool = Field(description="whether this head's own frames (or detections) have shown the target")
    seen: str | None = Field(description="when they last did")


class TrackTogetherOut(BaseModel):
    id: str
    state: Literal["acquiring", "tracking", "lost", "stopped"]
    since: str
    reason: str | None
    source: Literal["marker", "external"]
    marker: int | None
    world: list[float] | None = Field(description="the filtered world point now, metres (world/board frame)")
    velocity_m_s: list[float] | None
    covariance: list[list[float]] | None = Field(description="3x3 m^2: how well the point is known now")
    fixes: int = Field(description="the triangulations taken")
    refused: int = Field(description="sightings the triangulation refused (rays that miss, too narrow an angle)")
    last_refusal: str | None
    last_fix: dict | None = Field(description="the newest fix: its point, heads, angle, residuals, exposure skew")
    heads: dict[str, FollowerOut]


class FleetHeadTrackOut(BaseModel):
    role: Literal["sees", "looks"] | None = Field(description="'sees': its host tracks the target and publishes "
                                                              "its sightings; 'looks': it is pointed at the point")
    track: str | None = Field(description="its host's track id")
    detail: str | None = Field(description="why its host doesn't track it itself")
    sightings: int
    looks: int


class FleetTrackOut(TrackTogetherOut):
    heads: dict[str, FleetHeadTrackOut]
