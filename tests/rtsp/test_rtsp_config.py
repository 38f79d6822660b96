"""``[rtsp]`` (spec section 14): the defaults, and every refusal naming its key."""

import pytest

from calibration.errors import ConfigError
from pantilt_service.config_file import config_from_mapping


def config(rtsp, **server):
    return config_from_mapping({"server": server, "rtsp": rtsp,
                                "heads": [{"id": "h", "protocol": "flir-ptu", "port": "socket://127.0.0.1:1"}]})


def test_defaults_and_absent():
    r = config({}).rtsp
    assert (r.port, r.bitrate_kbps, r.keyframe_s, r.host) == (8554, 2000, 1.0, "127.0.0.1")
    assert config_from_mapping({"heads": []}).rtsp is None
    assert config({"keyframe_s": 2, "bitrate_kbps": 800}, host="0.0.0.0").rtsp.host == "0.0.0.0"


@pytest.mark.parametrize("rtsp,key", [
    ({"port": 8000}, "rtsp.port"),                   # server.port's
    ({"port": 70000}, "rtsp.port"),
    ({"keyframe_s": 0}, "rtsp.keyframe_s"),
    ({"keyframe_s": "1"}, "rtsp.keyframe_s"),
    ({"keyframe_s": True}, "rtsp.keyframe_s"),
    ({"bitrate_kbps": 10}, "rtsp.bitrate_kbps"),
    ({"bitrate_kbps": 1.5}, "rtsp.bitrate_kbps"),
    ({"bitrate": 2000}, "rtsp.bitrate"),
])
def test_refusals_name_their_key(rtsp, key):
    with pytest.raises(ConfigError) as e:
        config(rtsp, port=8000)
    assert e.value.key == key, (e.value.key, str(e.value))
