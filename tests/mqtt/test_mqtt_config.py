"""``[mqtt]`` (spec section 7): accepted as written in the spec, and every refusal names its key."""

import pytest

from calibration.errors import ConfigError
from pantilt_service.config_file import config_from_mapping

HEAD = {"id": "ptu1", "protocol": "flir-ptu", "port": "socket://127.0.0.1:4001"}


def cfg(**mqtt):
    return config_from_mapping({"heads": [HEAD], "mqtt": mqtt})


def test_the_spec_example_is_accepted():
    c = cfg(url="mqtt://127.0.0.1:1883", site="lab1", topic_prefix="pantilt", username="lab1",
            password="secret-secret", keepalive_s=30, discovery_prefix="homeassistant")
    m = c.mqtt
    assert (m.url, m.site, m.topic_prefix, m.username, m.keepalive_s, m.discovery_prefix) == \
        ("mqtt://127.0.0.1:1883", "lab1", "pantilt", "lab1", 30, "homeassistant")
    assert "secret" not in repr(m) and "secret" not in repr(c)


def test_absent_means_no_mqtt_and_defaults_apply():
    assert config_from_mapping({"heads": [HEAD]}).mqtt is None
    m = cfg(url="mqtts://broker.example:8883", site="s1").mqtt
    assert (m.topic_prefix, m.keepalive_s, m.discovery_prefix, m.username) == ("pantilt", 30, None, None)
    assert m.world_frame == "site:s1"   # a world shared with nobody until hosts name the same one


def test_hosts_name_the_world_frame_their_calibrations_share():
    assert cfg(url="mqtt://127.0.0.1", site="lab2", world="hall-2").mqtt.world_frame == "hall-2"


@pytest.mark.parametrize("mqtt, key", [
    ({"site": "lab1"}, "mqtt.url"),
    ({"url": "http://127.0.0.1:1883", "site": "lab1"}, "mqtt.url"),
    ({"url": "mqtt://127.0.0.1:notaport", "site": "lab1"}, "mqtt.url"),
    ({"url": "mqtt://u:pw@127.0.0.1", "site": "lab1"}, "mqtt.url"),
    ({"url": "mqtt://127.0.0.1"}, "mqtt.site"),
    ({"url": "mqtt://127.0.0.1", "site": "lab/1"}, "mqtt.site"),
    ({"url": "mqtt://127.0.0.1", "site": "+"}, "mqtt.site"),
    ({"url": "mqtt://127.0.0.1", "site": "_reply"}, "mqtt.site"),
    ({"url": "mqtt://127.0.0.1", "site": "a", "topic_prefix": "pan#tilt"}, "mqtt.topic_prefix"),
    ({"url": "mqtt://127.0.0.1", "site": "a", "keepalive_s": 0}, "mqtt.keepalive_s"),
    ({"url": "mqtt://127.0.0.1", "site": "a", "password": "x"}, "mqtt.username"),
    ({"url": "mqtt://127.0.0.1", "site": "a", "ca_file": "/nonexistent/ca.pem"}, "mqtt.ca_file"),
    ({"url": "mqtt://127.0.0.1", "site": "a", "qos": 2}, "mqtt.qos"),
    ({"url": "mqtt://127.0.0.1", "site": "a", "world": "hall/2"}, "mqtt.world"),
    ({"url": "mqtt://127.0.0.1", "site": "a", "world": 7}, "mqtt.world"),
])
def test_refusals_name_the_key(mqtt, key):
    with pytest.raises(ConfigError) as e:
        cfg(**mqtt)
    assert e.value.key == key, (e.value, e.value.key)
