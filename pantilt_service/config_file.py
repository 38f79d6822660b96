"""Reading the service configuration (spec section 3): ``load_config(path) -> Config``.

Every table is checked against its allowed keys and every value against what
makes sense; a :class:`ConfigError` names the offending key (dotted, with the
head's index, e.g. ``heads[1].address``) so a person can fix the file.
"""

from __future__ import annotations

import math
from pathlib import Path

from calibration.board import BoardSpec, board_spec_from_mapping
from calibration.errors import ConfigError, reject_unknown_keys
from drivers.registry import PROTOCOLS, unit_class, unit_options
from drivers.tomlfile import load_toml

from .config import (DEFAULT_BACKLASH_GROWTH_DEG, ROLES, Config, HeadConfig, MqttConfig, OnvifConfig, OnvifUserConfig,
                     RetentionConfig, RotctldConfig, RtspConfig, ServerConfig, SoftLimits, TokenConfig)

#: an approach this long is a typo, not a dead band (a FLIR PTU's finest mode counts ~ 200000 steps a turn)
MAX_APPROACH_STEPS = 10000
PARITIES = ("N", "E", "O", "M", "S")
STREAM_ENCODINGS = ("JPEG", "H264", "MPEG4")

_TOP_KEYS = {"server", "heads", "tokens", "onvif", "mqtt", "rotctld", "retention", "rtsp"}
_RETENTION_KEYS = {"runs_days", "station_images_days", "audit_days"}
_SERVER_KEYS = {"host", "port", "database", "cors_origins", "max_body_bytes", "log_level", "header_timeout_s",
                "body_timeout_s", "max_idle_connections", "max_connections"}
_HEAD_KEYS = {"id", "protocol", "port", "baudrate", "address", "camera", "board", "parity", "timeout", "limits",
              "name", "fov_deg", "options", "default_depth_m", "schedules",
              "track_dictionary", "approach_steps", "backlash_growth_deg"}
_LIMIT_KEYS = {"pan_steps", "tilt_steps"}
_TOKEN_KEYS = {"token", "token_sha256", "role", "name"}
_ONVIF_KEYS = {"port", "discovery", "users", "stream_uri", "stream_encoding"}
_ONVIF_USER_KEYS = {"username", "password", "role"}
_ROTCTLD_KEYS = {"port", "head", "azimuth_offset_deg", "host"}
_RTSP_KEYS = {"port", "bitrate_kbps", "keyframe_s", "host"}
_MQTT_KEYS = {"url", "site", "topic_prefix", "username", "password", "keepalive_s", "discovery_prefix", "ca_file",
              "world"}


def known_protocols() -> tuple[str, ...]:
    """The protocols the drivers know (the registry's table)."""
    return tuple(PROTOCOLS)


def load_config(path: str | Path) -> Config:
    """Read and validate a configuration TOML file."""
    path = Path(path)
    config = config_from_mapping(load_toml(path, "configuration file"))
    config.source = str(path)
    db = Path(config.server.database)
    if not db.is_absolute():   # relative to the file, so a service started anywhere finds the same database
        config.server.database = str(path.parent / db)
    return config


def config_from_mapping(data: dict) -> Config:
    """Validate a parsed configuration; every error names its key."""
    if not isinstance(data, dict):
        raise ConfigError("the configuration must be a TOML table")
    reject_unknown_keys(data, _TOP_KEYS, "")
    server = _server(data.get("server", {}))
    heads = _tables(data, "heads", _head)
    repeat = _repeat([h.id for h in heads])
    if repeat:
        i, j = repeat
        raise ConfigError(f"heads[{i}].id {heads[i].id!r} duplicates heads[{j}].id", f"heads[{i}].id")
    tokens = _tables(data, "tokens", _token)
    repeat = _repeat([t.digest() for t in tokens])
    if repeat:
        i, j = repeat
        raise ConfigError(f"tokens[{i}] is the same token as tokens[{j}]", f"tokens[{i}]")
    onvif = _onvif(data["onvif"], server) if "onvif" in data else None
    mqtt = _mqtt(data["mqtt"]) if "mqtt" in data else None
    rotctld = _rotctld(data["rotctld"], heads, server) if "rotctld" in data else None
    rtsp = _rtsp(data["rtsp"], server) if "rtsp" in data else None
    return Config(server, heads, tokens, onvif=onvif, mqtt=mqtt, rotctld=rotctld, rtsp=rtsp,
                  retention=_retention(data.get("retention", {})))


def _tables(data: dict, key: str, parse) -> list:
    """``[[key]]``, each table parsed by ``parse(table, index)``."""
    raw = data.get(key, [])
    if not isinstance(raw, list):
        raise ConfigError(f"{key} must be an array of tables ([[{key}]])", key)
    return [parse(t, i) for i, t in enumerate(raw)]


def _repeat(values: list) -> tuple[int, int] | None:
    """(index, index of its first occurrence) of the first value seen before, or None."""
    first: dict = {}
    for i, v in enumerate(values):
        if v in first:
            return i, first[v]
        first[v] = i
    return None


def _rtsp(t, server: ServerConfig) -> RtspConfig:
    t = _table(t, "rtsp")
    reject_unknown_keys(t, _RTSP_KEYS, "rtsp")
    r = RtspConfig(port=_int(t, "port", "rtsp", 8554, 0, 65535), host=_str(t, "host", "rtsp", server.host),
                   bitrate_kbps=_int(t, "bitrate_kbps", "rtsp", 2000, 50, 50_000))
    if r.port and r.port == server.port:
        raise ConfigError(f"rtsp.port {r.port} is server.port too; the RTSP server needs a port of its own",
                          "rtsp.port")
    k = t.get("keyframe_s", r.keyframe_s)
    if isinstance(k, bool) or not isinstance(k, (int, float)) or not 0.1 <= k <= 60:
        raise ConfigError(f"rtsp.keyframe_s must be a number of seconds from 0.1 to 60, not {k!r}", "rtsp.keyframe_s")
    r.keyframe_s = float(k)
    return r


def _rotctld(t, heads, server: ServerConfig) -> RotctldConfig:
    t = _table(t, "rotctld")
    reject_unknown_keys(t, _ROTCTLD_KEYS, "rotctld")
    ids = [h.id for h in heads]
    head = _str(t, "head", "rotctld", ids[0] if len(ids) == 1 else None)
    if head is None:
        raise ConfigError(f"rotctld.head is missing: it names the head the rotator protocol steers (one of "
                          f"{', '.join(ids) or 'no heads configured'})", "rotctld.head")
    if head not in ids:
        raise ConfigError(f"rotctld.head {head!r} is no configured head ({', '.join(ids) or 'none'})",
                          "rotctld.head")
    r = RotctldConfig(head=head, port=_int(t, "port", "rotctld", 4533, 0, 65535),
                      host=_str(t, "host", "rotctld", "127.0.0.1"))
    if r.port and r.port == server.port:
        raise ConfigError(f"rotctld.port {r.port} is server.port too; the rotator door needs a port of its own",
                          "rotctld.port")
    off = t.get("azimuth_offset_deg", 0.0)
    if isinstance(off, bool) or not isinstance(off, (int, float)) or not math.isfinite(off):
        raise ConfigError(f"rotctld.azimuth_offset_deg must be a number of degrees, not {off!r}",
                          "rotctld.azimuth_offset_deg")
    r.azimuth_offset_deg = float(off)
    return r


def _table(v, key: str) -> dict:
    if not isinstance(v, dict):
        raise ConfigError(f"[{key}] must be a table", key)
    return v


def _str(t: dict, key: str, where: str, default=None, *, required=False) -> str | None:
    full = f"{where}.{key}"
    if key not in t:
        if required:
            raise ConfigError(f"missing key '{full}'", full)
        return default
    v = t[key]
    if not isinstance(v, str) or not v.strip():
        raise ConfigError(f"{full} must be a non-empty string, not {v!r}", full)
    return v


def _int(t: dict, key: str, where: str, default: int, lo: int | None = None, hi: int | None = None) -> int:
    full = f"{where}.{key}"
    if key not in t:
        return default
    v = t[key]
    if isinstance(v, bool) or not isinstance(v, int):
        raise ConfigError(f"{full} must be a whole number, not {v!r}", full)
    if lo is not None and v < lo or hi is not None and v > hi:
        rng = f"{lo}..{hi}" if hi is not None else f">= {lo}"
        raise ConfigError(f"{full} must be in {rng}, not {v}", full)
    return v


def _retention(t) -> RetentionConfig:
    t = _table(t, "retention")
    reject_unknown_keys(t, _RETENTION_KEYS, "retention")
    r = RetentionConfig()
    for key in _RETENTION_KEYS:
        setattr(r, key, _int(t, key, "retention", getattr(r, key), 0, 100 * 366))
    return r


def _server(t) -> ServerConfig:
    t = _table(t, "server")
    reject_unknown_keys(t, _SERVER_KEYS, "server")
    s = ServerConfig()
    s.host = _str(t, "host", "server", s.host)
    s.port = _int(t, "port", "server", s.port, 0, 65535)
    s.database = _str(t, "database", "server", s.database)
    origins = t.get("cors_origins", [])
    if not isinstance(origins, list) or not all(isinstance(o, str) and o for o in origins):
        raise ConfigError(f"server.cors_origins must be a list of origin strings, not {origins!r}",
                          "server.cors_origins")
    s.cors_origins = list(origins)
    s.max_body_bytes = _int(t, "max_body_bytes", "server", s.max_body_bytes, 1024, 1 << 30)
    level = _str(t, "log_level", "server", s.log_level)
    if level.lower() not in ("debug", "info", "warning", "error", "critical"):
        raise ConfigError(f"server.log_level must be debug, info, warning, error or critical, not {level!r}",
                          "server.log_level")
    s.log_level = level.lower()
    for key in ("header_timeout_s", "body_timeout_s"):
        v = t.get(key, getattr(s, key))
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) or not 0.1 <= v <= 3600:
            raise ConfigError(f"server.{key} must be a number of seconds in 0.1..3600, not {v!r}", f"server.{key}")
        setattr(s, key, float(v))
    s.max_idle_connections = _int(t, "max_idle_connections", "server", s.max_idle_connections, 1, 100_000)
    s.max_connections = _int(t, "max_connections", "server", s.max_connections, 1, 100_000)
    return s


def _head(t, i: int) -> HeadConfig:
    where = f"heads[{i}]"
    t = _table(t, where)
    reject_unknown_keys(t, _HEAD_KEYS, where)
    head_id = _str(t, "id", where, required=True)
    if not all(c.isalnum() or c in "-_." for c in head_id):
        raise ConfigError(f"{where}.id {head_id!r} may hold only letters, digits, '-', '_' and '.' "
                          "(it appears in URLs)", f"{where}.id")
    protocols = known_protocols()
    protocol = t.get("protocol")
    if protocol is None:
        raise ConfigError(f"missing key '{where}.protocol'", f"{where}.protocol")
    if protocol not in protocols:
        raise ConfigError(f"{where}.protocol must be one of {', '.join(protocols)}, not {protocol!r}",
                          f"{where}.protocol")
    port = _str(t, "port", where, required=True)
    baudrate = _int(t, "baudrate", where, 9600, 1)
    address = _int(t, "address", where, 1, 1, 255)
    addresses = getattr(unit_class(protocol), "ADDRESSES", None)     # a protocol's own range (VISCA: 1..7)
    if addresses is not None and address not in addresses:
        raise ConfigError(f"{where}.address must be {addresses[0]}..{addresses[-1]} for a {protocol} unit, "
                          f"not {address}", f"{where}.address")
    camera = t.get("camera")
    if camera is not None:
        if isinstance(camera, bool) or not isinstance(camera, (str, int)) or (isinstance(camera, str)
                                                                                and not camera.strip()):
            raise ConfigError(f"{where}.camera must be a snapshot/stream URL or a V4L2 index, not {camera!r}",
                              f"{where}.camera")
        if isinstance(camera, int) and camera < 0:
            raise ConfigError(f"{where}.camera index must not be negative, not {camera}", f"{where}.camera")
    board = board_spec_from_mapping(t["board"], f"{where}.board") if "board" in t else BoardSpec()
    parity = t.get("parity", "N")
    if parity not in PARITIES:
        raise ConfigError(f"{where}.parity must be one of {', '.join(PARITIES)}, not {parity!r}", f"{where}.parity")
    timeout = t.get("timeout", 1.0)
    if isinstance(timeout, bool) or not isinstance(timeout, (int, float)) or not math.isfinite(timeout) \
            or not 0 < timeout <= 60:
        raise ConfigError(f"{where}.timeout must be seconds in (0, 60], not {timeout!r}", f"{where}.timeout")
    limits = _soft_limits(t["limits"], f"{where}.limits") if "limits" in t else None
    name = _str(t, "name", where, None)
    fov = t.get("fov_deg")
    if fov is not None:
        if not (isinstance(fov, list) and len(fov) == 2 and all(
                isinstance(v, (int, float)) and not isinstance(v, bool) and 0 < v < 180 for v in fov)):
            raise ConfigError(f"{where}.fov_deg must be [horizontal, vertical] degrees, each in (0, 180), "
                              f"not {fov!r}", f"{where}.fov_deg")
        fov = (float(fov[0]), float(fov[1]))
    options = t.get("options", {})
    unit_options(protocol, options, f"{where}.options")     # unknown keys and bad values refused now, named
    if options.get("user_limits") is True and (limits is None or (limits.pan_steps is None
                                                                   and limits.tilt_steps is None)):
        raise ConfigError(f"{where}.options.user_limits = true puts the head's limits on the unit, and "
                          f"{where}.limits gives none (pan_steps / tilt_steps)", f"{where}.options.user_limits")
    depth = t.get("default_depth_m", 10.0)
    if isinstance(depth, bool) or not isinstance(depth, (int, float)) or not math.isfinite(depth) or not depth > 0:
        raise ConfigError(f"{where}.default_depth_m must be a positive number of metres, not {depth!r}",
                          f"{where}.default_depth_m")
    schedules = t.get("schedules", [])   # the tables as written; the core's scheduler validates them at start
    if not isinstance(schedules, list):
        raise ConfigError(f"{where}.schedules must be an array of tables ([[heads.schedules]])", f"{where}.schedules")
    track_dictionary = t.get("track_dictionary", "DICT_4X4_50")
    import cv2
    if not (isinstance(track_dictionary, str) and track_dictionary.startswith("DICT_")
            and isinstance(getattr(cv2.aruco, track_dictionary, None), int)):
        raise ConfigError(f"{where}.track_dictionary must be an OpenCV ArUco dictionary such as DICT_4X4_50, not "
                          f"{track_dictionary!r}", f"{where}.track_dictionary")
    growth = t.get("backlash_growth_deg", DEFAULT_BACKLASH_GROWTH_DEG)
    if isinstance(growth, bool) or not isinstance(growth, (int, float)) or not math.isfinite(growth) \
            or not growth > 0:
        raise ConfigError(f"{where}.backlash_growth_deg must be a positive number of degrees, not {growth!r}",
                          f"{where}.backlash_growth_deg")
    return HeadConfig(head_id, protocol, port, baudrate, address, camera, board, parity, float(timeout), limits,
                      name, fov, dict(options), float(depth), list(schedules), track_dictionary,
                      _approach_steps(t, where), float(growth))


def _approach_steps(t: dict, where: str) -> tuple[int, int] | None:
    """``approach_steps = [pan, tilt]``: whole steps >= 0 (0 leaves that axis straight); absent: None."""
    if "approach_steps" not in t:
        return None
    v = t["approach_steps"]
    if not (isinstance(v, list) and len(v) == 2
            and all(isinstance(x, int) and not isinstance(x, bool) and 0 <= x <= MAX_APPROACH_STEPS for x in v)):
        raise ConfigError(f"{where}.approach_steps must be [pan_steps, tilt_steps], two whole step counts in "
                          f"0..{MAX_APPROACH_STEPS} (how far below its target a move turns back up), not {v!r}",
                          f"{where}.approach_steps")
    return (v[0], v[1])


def _soft_limits(t, where: str) -> SoftLimits:
    t = _table(t, where)
    reject_unknown_keys(t, _LIMIT_KEYS, where)
    out = SoftLimits()
    for key in _LIMIT_KEYS:
        if key in t:
            v = t[key]
            if not (isinstance(v, list) and len(v) == 2
                    and all(isinstance(x, int) and not isinstance(x, bool) for x in v)):
                raise ConfigError(f"{where}.{key} must be two whole step counts [min, max], not {v!r}",
                                  f"{where}.{key}")
            if v[0] >= v[1]:
                raise ConfigError(f"{where}.{key} is inverted or empty: min {v[0]} must be below max {v[1]}",
                                  f"{where}.{key}")
            setattr(out, key, (v[0], v[1]))
    return out


def _mqtt(t) -> MqttConfig:
    from urllib.parse import urlsplit
    t = _table(t, "mqtt")
    reject_unknown_keys(t, _MQTT_KEYS, "mqtt")
    url = _str(t, "url", "mqtt", required=True)
    try:
        u = urlsplit(url)
        u.port   # noqa: B018 (raises on a port that is no number)
    except ValueError as e:
        raise ConfigError(f"mqtt.url {url!r} is not a URL: {e}", "mqtt.url") from None
    if u.scheme not in ("mqtt", "mqtts") or not u.hostname:
        raise ConfigError(f"mqtt.url must be mqtt://HOST[:PORT] or mqtts://HOST[:PORT], not {url!r}", "mqtt.url")
    if u.password:
        raise ConfigError("mqtt.url must not hold a password: give mqtt.username and mqtt.password", "mqtt.url")
    names = {}
    for key in ("site", "topic_prefix", "discovery_prefix", "world"):
        v = _str(t, key, "mqtt", None, required=key == "site")
        if v is not None and (not v[0].isalnum() or not all(c.isalnum() or c in "-_." for c in v)):
            raise ConfigError(f"mqtt.{key} {v!r} may hold only letters, digits, '-', '_' and '.', starting with a "
                              "letter or digit (it is a topic level)", f"mqtt.{key}")
        names[key] = v
    username = _str(t, "username", "mqtt", u.username)
    password = t.get("password")
    if password is not None and not isinstance(password, str):
        raise ConfigError("mqtt.password must be a string", "mqtt.password")
    if password is not None and username is None:
        raise ConfigError("mqtt.password needs mqtt.username", "mqtt.username")
    keepalive = _int(t, "keepalive_s", "mqtt", 30, 1, 3600)
    ca_file = _str(t, "ca_file", "mqtt", None)
    if ca_file is not None and not Path(ca_file).is_file():
        raise ConfigError(f"mqtt.ca_file {ca_file!r} is not a file", "mqtt.ca_file")
    return MqttConfig(url=url, site=names["site"], topic_prefix=names["topic_prefix"] or "pantilt",
                      username=username, password=password, keepalive_s=keepalive,
                      discovery_prefix=names["discovery_prefix"], ca_file=ca_file, world=names["world"])


def _token(t, i: int) -> TokenConfig:
    where = f"tokens[{i}]"
    t = _table(t, where)
    reject_unknown_keys(t, _TOKEN_KEYS, where)
    has_plain, has_hash = "token" in t, "token_sha256" in t
    if has_plain == has_hash:
        raise ConfigError(f"{where} must have exactly one of 'token' or 'token_sha256'", f"{where}.token")
    role = t.get("role")
    if role not in ROLES:
        # the role is safe to echo; the token never is
        raise ConfigError(f"{where}.role must be one of {', '.join(ROLES)}, not {role!r}", f"{where}.role")
    name = _str(t, "name", where, None)
    if has_plain:
        tok = t["token"]
        if not isinstance(tok, str) or len(tok) < 16:
            raise ConfigError(f"{where}.token must be a string of at least 16 characters "
                              "(a short token is guessable)", f"{where}.token")
        return TokenConfig(role, token=tok, name=name)
    h = t["token_sha256"]
    if not isinstance(h, str) or len(h) != 64 or any(c not in "0123456789abcdefABCDEF" for c in h):
        raise ConfigError(f"{where}.token_sha256 must be 64 hexadecimal digits (a sha256 digest)",
                          f"{where}.token_sha256")
    return TokenConfig(role, token_sha256=h.lower(), name=name)


def _onvif(t, server: ServerConfig) -> OnvifConfig:
    t = _table(t, "onvif")
    reject_unknown_keys(t, _ONVIF_KEYS, "onvif")
    o = OnvifConfig()
    o.port = _int(t, "port", "onvif", o.port, 0, 65535)
    if o.port and o.port == server.port:
        raise ConfigError(f"onvif.port {o.port} is server.port too; the ONVIF device needs a port of its own",
                          "onvif.port")
    if "discovery" in t and not isinstance(t["discovery"], bool):
        raise ConfigError(f"onvif.discovery must be true or false, not {t['discovery']!r}", "onvif.discovery")
    o.discovery = t.get("discovery", o.discovery)
    o.stream_uri = _str(t, "stream_uri", "onvif", None)
    enc = _str(t, "stream_encoding", "onvif", o.stream_encoding)
    if enc not in STREAM_ENCODINGS:
        raise ConfigError(f"onvif.stream_encoding must be one of {', '.join(STREAM_ENCODINGS)}, not {enc!r}",
                          "onvif.stream_encoding")
    if enc != "JPEG" and o.stream_uri is None:
        raise ConfigError(f"onvif.stream_encoding {enc!r} needs onvif.stream_uri: the head's own stream is MJPEG",
                          "onvif.stream_encoding")
    o.stream_encoding = enc
    users = t.get("users", [])
    if not isinstance(users, list):
        raise ConfigError("onvif.users must be an array of tables ([[onvif.users]])", "onvif.users")
    seen: dict[str, int] = {}
    for i, u in enumerate(users):
        where = f"onvif.users[{i}]"
        u = _table(u, where)
        reject_unknown_keys(u, _ONVIF_USER_KEYS, where)
        name = _str(u, "username", where, required=True)
        if len(name) > 64 or any(c.isspace() for c in name):
            raise ConfigError(f"{where}.username must be at most 64 characters without spaces", f"{where}.username")
        if name in seen:
            raise ConfigError(f"{where}.username {name!r} duplicates onvif.users[{seen[name]}]", f"{where}.username")
        seen[name] = i
        pw = u.get("password")
        if not isinstance(pw, str) or len(pw) < 8:
            raise ConfigError(f"{where}.password must be a string of at least 8 characters", f"{where}.password")
        role = u.get("role")
        if role not in ROLES:
            raise ConfigError(f"{where}.role must be one of {', '.join(ROLES)}, not {role!r}", f"{where}.role")
        o.users.append(OnvifUserConfig(name, pw, role))
    return o
