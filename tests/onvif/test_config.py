"""``[onvif]`` and ``heads.fov_deg`` in the service configuration: every refusal names its key."""

import pytest

from calibration.errors import ConfigError
from pantilt_service.config_file import config_from_mapping


def head(**kw):
    return {"id": "ptu1", "protocol": "flir-ptu", "port": "socket://127.0.0.1:1", **kw}


def test_an_onvif_table_with_users():
    c = config_from_mapping({"heads": [head(fov_deg=[62, 48.5])], "onvif": {
        "port": 8081, "discovery": False, "users": [{"username": "nvr", "password": "a-long-one", "role": "operator"},
                                                    {"username": "ha", "password": "another-one", "role": "viewer"}]}})
    assert (c.onvif.port, c.onvif.discovery) == (8081, False)
    assert [(u.username, u.role) for u in c.onvif.users] == [("nvr", "operator"), ("ha", "viewer")]
    assert "a-long-one" not in repr(c.onvif)          # a password never shows in a log or traceback
    assert c.heads[0].fov_deg == (62.0, 48.5)
    assert config_from_mapping({}).onvif is None       # absent: no ONVIF service
    d = config_from_mapping({"onvif": {}}).onvif
    assert (d.port, d.discovery, d.users, d.stream_encoding) == (8080, True, [], "JPEG")


@pytest.mark.parametrize("table, key", [
    ({"onvif": {"port": 8000}}, "onvif.port"),                     # server.port's
    ({"onvif": {"port": 70000}}, "onvif.port"),
    ({"onvif": {"discovery": "yes"}}, "onvif.discovery"),
    ({"onvif": {"users": {"username": "x"}}}, "onvif.users"),
    ({"onvif": {"users": [{"username": "nvr", "password": "short", "role": "operator"}]}}, "onvif.users[0].password"),
    ({"onvif": {"users": [{"username": "nvr", "password": "long-enough", "role": "root"}]}}, "onvif.users[0].role"),
    ({"onvif": {"users": [{"username": "a b", "password": "long-enough", "role": "viewer"}]}},
     "onvif.users[0].username"),
    ({"onvif": {"users": [{"username": "a", "password": "long-enough", "role": "viewer"}] * 2}},
     "onvif.users[1].username"),
    ({"onvif": {"users": [{"username": "a", "password": "long-enough", "role": "viewer", "token": "x"}]}},
     "onvif.users[0].token"),
    ({"onvif": {"stream_encoding": "H264"}}, "onvif.stream_encoding"),   # the head's own stream is MJPEG
    ({"onvif": {"stream_encoding": "H265", "stream_uri": "rtsp://x/{id}"}}, "onvif.stream_encoding"),
    ({"onvif": {"colour": "red"}}, "onvif.colour"),
    ({"heads": [head(fov_deg=[60])]}, "heads[0].fov_deg"),
    ({"heads": [head(fov_deg=[0, 40])]}, "heads[0].fov_deg"),
])
def test_bad_onvif_settings_are_refused_by_key(table, key):
    with pytest.raises(ConfigError) as e:
        config_from_mapping(table)
    assert e.value.key == key, str(e.value)
