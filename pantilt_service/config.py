"""The service configuration (spec section 3): the settings every part of the service is built from
(:class:`Config` and its tables), as :mod:`pantilt_service.config_file` reads them from a file.
"""

from __future__ import annotations

import hashlib
import ipaddress
from dataclasses import dataclass, field

from calibration.board import BoardSpec
from calibration.errors import ConfigError

ROLES = ("viewer", "operator", "admin")
#: how much a verification's measured dead band may grow over the previous figure before it says so
DEFAULT_BACKLASH_GROWTH_DEG = 0.05


@dataclass
class ServerConfig:
    host: str = "127.0.0.1"
    port: int = 8000
    database: str = "pantilt.db"
    cors_origins: list[str] = field(default_factory=list)
    max_body_bytes: int = 1 << 20
    log_level: str = "info"
    # every HTTP door's listener (REST, ONVIF, the fleet front): slow and idle clients (edge/connections.py)
    header_timeout_s: float = 10.0       # a connection's request headers must arrive within this
    body_timeout_s: float = 30.0         # ... and its body within this of the headers
    max_idle_connections: int = 100      # connections waiting for a request; a new one closes the oldest
    max_connections: int = 500           # beyond this, 503 (a halt never)


@dataclass
class RetentionConfig:
    """``[retention]`` (spec section 7, extended): how many days the service keeps finished runs (with their
    events and verification results), their station images, and audit records; 0 keeps them for ever.
    A running run, and the run of any calibration still stored, are never pruned."""
    runs_days: int = 365
    station_images_days: int = 90
    audit_days: int = 365


@dataclass
class SoftLimits:
    """Limits (steps, inclusive) narrower than the unit's own; None leaves an axis to the unit."""
    pan_steps: tuple[int, int] | None = None
    tilt_steps: tuple[int, int] | None = None


@dataclass
class HeadConfig:
    """One ``[[heads]]`` entry; ``drivers.registry.open_unit`` reads protocol/port/baudrate/address/parity/timeout
    and ``options`` (``[heads.options]``, spec section 7: the driver's own knobs, checked here by the driver)."""
    id: str
    protocol: str
    port: str
    baudrate: int = 9600
    address: int = 1
    camera: str | int | None = None
    board: BoardSpec = field(default_factory=BoardSpec)
    parity: str = "N"
    timeout: float = 1.0
    limits: SoftLimits | None = None
    name: str | None = None
    fov_deg: tuple[float, float] | None = None     # nominal (horizontal, vertical) field of view, uncalibrated
    options: dict = field(default_factory=dict)
    default_depth_m: float = 10.0   # how far a clicked / FOV-space target is taken to be when its ray misses the board
    schedules: list = field(default_factory=list)   # [[heads.schedules]] tables: the core's scheduler reads them
    track_dictionary: str = "DICT_4X4_50"   # the ArUco dictionary a track's {"marker": N} is found in
    #: a geared head's moves finish from below on each axis by at least this many steps (backlash); None: straight
    approach_steps: tuple[int, int] | None = None
    backlash_growth_deg: float = DEFAULT_BACKLASH_GROWTH_DEG   # a verification's dead band grown by more: "grown"


@dataclass
class TokenConfig:
    """A bearer token: either the token itself or its sha256 hex digest, and a role."""
    role: str
    token: str | None = None
    token_sha256: str | None = None
    name: str | None = None

    def digest(self) -> bytes:
        """The sha256 digest of the token (what the service compares in constant time)."""
        if self.token_sha256 is not None:
            return bytes.fromhex(self.token_sha256)
        return hashlib.sha256(self.token.encode()).digest()

    def __repr__(self) -> str:   # never show a token, even in a traceback
        return f"TokenConfig(role={self.role!r}, name={self.name!r})"


@dataclass
class OnvifUserConfig:
    """An ``[[onvif.users]]`` entry: WS-UsernameToken digests need the plain password."""
    username: str
    password: str
    role: str

    def __repr__(self) -> str:   # never show a password, even in a traceback
        return f"OnvifUserConfig(username={self.username!r}, role={self.role!r})"


@dataclass
class OnvifConfig:
    """``[onvif]`` (spec section 9); its listen address is ``server.host``.

    ``stream_uri``: what GetStreamUri gives instead of the head's MJPEG stream (``{id}`` is the head id),
    e.g. an RTSP restream; ``stream_encoding`` is then what that stream carries.
    """
    port: int = 8080
    discovery: bool = True
    users: list[OnvifUserConfig] = field(default_factory=list)
    stream_uri: str | None = None
    stream_encoding: str = "JPEG"


@dataclass
class MqttConfig:
    """``[mqtt]`` (spec sections 7 and 10): this host's heads on a broker, as site ``site``."""
    url: str
    site: str
    topic_prefix: str = "pantilt"
    username: str | None = None
    password: str | None = None
    keepalive_s: int = 30
    discovery_prefix: str | None = None   # Home Assistant MQTT discovery, off without it
    ca_file: str | None = None            # mqtts:// with a private CA; the system's CAs without it
    # the world frame this host's calibrations are in, published beside each one: hosts whose heads
    # were calibrated on the board lying in one place name the same world, and the fleet front combines
    # only heads of one world (triangulate, look, ray); None: the site's own (shared with nobody)
    world: str | None = None

    @property
    def world_frame(self) -> str:
        return self.world or f"site:{self.site}"

    def __repr__(self) -> str:   # never show the password
        return f"MqttConfig(url={self.url!r}, site={self.site!r}, username={self.username!r})"


@dataclass
class RotctldConfig:
    """``[rotctld]`` (spec section 14): hamlib's rotator protocol steering one head.

    ``host``: the listen address, loopback by default: the protocol has no credentials, so whoever
    reaches the port steers the head."""
    head: str
    port: int = 4533
    azimuth_offset_deg: float = 0.0
    host: str = "127.0.0.1"


@dataclass
class RtspConfig:
    """``[rtsp]`` (spec section 14): ``rtsp://HOST:PORT/<head id>``, H.264, one encoder per head.

    ``host``: the listen address, ``server.host`` unless given (its clients authenticate: HTTP Digest)."""
    port: int = 8554
    bitrate_kbps: int = 2000
    keyframe_s: float = 1.0
    host: str = "127.0.0.1"


@dataclass
class Config:
    server: ServerConfig = field(default_factory=ServerConfig)
    heads: list[HeadConfig] = field(default_factory=list)
    tokens: list[TokenConfig] = field(default_factory=list)
    source: str = "<config>"
    onvif: OnvifConfig | None = None
    mqtt: MqttConfig | None = None
    rotctld: RotctldConfig | None = None
    retention: RetentionConfig = field(default_factory=RetentionConfig)
    rtsp: RtspConfig | None = None

    def head(self, head_id: str) -> HeadConfig:
        for h in self.heads:
            if h.id == head_id:
                return h
        known = ", ".join(h.id for h in self.heads) or "none"
        raise ConfigError(f"no head '{head_id}' in the configuration (known: {known})", "heads.id")

    @property
    def auth_required(self) -> bool:
        return bool(self.tokens)

    def check_exposure(self, host: str | None = None) -> None:
        """Refuse to listen beyond loopback without tokens (an open API on the network moves heads)."""
        host = self.server.host if host is None else host
        if not self.tokens and not is_loopback(host):
            raise ConfigError(f"server.host {host!r} is not a loopback address and no [[tokens]] are configured; "
                              "add tokens or listen on 127.0.0.1", "server.host")


def is_loopback(host: str) -> bool:
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False
