"""The FLIR PTU's own modes, set from the configuration: speeds, acceleration, step mode, user limits.

Against the simulated unit over a real TCP socket (and the registry's path from a
head's configuration). What the unit holds is checked on the wire by raw queries on
a fresh connection, as an operator's terminal would, not only through the driver.
"""

from __future__ import annotations

import math
import socket
import time

import pytest

from drivers.errors import ConfigError, LimitError
from drivers.registry import open_unit, unit_options

D46_ARCSEC = 185.1428      # the example rig's half step


def raw(handle, *commands: bytes) -> list[bytes]:
    """Each command's reply line on a fresh connection (the unit keeps its modes across connections)."""
    host, port = handle.url.removeprefix("socket://").rsplit(":", 1)
    replies = []
    time.sleep(0.05)          # the simulator frees its port once the driver's connection is gone
    with socket.create_connection((host, int(port)), timeout=2) as s:
        s.sendall(b"ED FT ")
        buf = b""
        while buf.count(b"\r\n") < 2:
            buf += s.recv(4096)
        for c in commands:
            s.sendall(c + b" ")
            buf = b""
            while not buf.endswith(b"\r\n"):
                buf += s.recv(4096)
            replies.append(buf.strip())
    return replies


@pytest.fixture
def opened():
    made = []

    def open_(handle, **options):
        config = handle.head_config()
        config["options"] = {**config.get("options", {}), **options}
        unit = open_unit(config, open=True)
        made.append(unit)
        return unit

    yield open_
    for u in made:
        u.close()


# ---------------------------------------------------------------------------- configuration load
def test_mode_options_are_checked_when_the_configuration_is_loaded_naming_the_key():
    assert unit_options("flir-ptu", {"step_mode": "eighth", "base_speed": 400, "upper_speed": [2000, 1500],
                                     "acceleration": 1200, "user_limits": True}) == {
        "step_mode": "eighth", "base_speed": 400, "upper_speed": [2000, 1500], "acceleration": 1200,
        "user_limits": True}
    for table, key, words in (({"step_mode": "sixteenth"}, "heads[0].options.step_mode", "full, half"),
                              ({"acceleration": 0}, "heads[0].options.acceleration", ">= 1"),
                              ({"base_speed": 900, "upper_speed": 800}, "heads[0].options.base_speed", "above"),
                              ({"upper_speed": [1, 2, 3]}, "heads[0].options.upper_speed", "[pan, tilt]"),
                              ({"acceleraton": 100}, "heads[0].options.acceleraton", "acceleration")):
        with pytest.raises(ConfigError) as e:
            unit_options("flir-ptu", table, "heads[0].options")
        assert e.value.key == key and words in str(e.value), (table, str(e.value))


# ---------------------------------------------------------------------------- speeds and acceleration
def test_speeds_and_acceleration_are_set_at_bring_up_and_read_back(start_sim, opened):
    h = start_sim("flir-ptu", "tcp")
    unit = opened(h, base_speed=400, upper_speed=[2000, 1500], acceleration=[1200, 900])
    assert unit.motor_settings() == {
        "pan": {"step_mode": "half", "base_speed": 400, "upper_speed": 2000, "acceleration": 1200},
        "tilt": {"step_mode": "half", "base_speed": 400, "upper_speed": 1500, "acceleration": 900}}
    assert unit.speed_bounds()["tilt"][1] == 1500          # the driver's bound is the unit's new one
    assert unit.health().extra["motor"]["pan"]["acceleration"] == 1200
    unit.close()
    assert raw(h, b"PB", b"PU", b"PA", b"TU", b"TA") == [b"* 400", b"* 2000", b"* 1200", b"* 1500", b"* 900"]

    # a unit that lost them (factory defaults restored behind the driver's back) gets them again on open
    raw(h, b"DF")
    unit = opened(h, base_speed=400, upper_speed=[2000, 1500], acceleration=[1200, 900])
    assert unit.motor_settings()["pan"]["acceleration"] == 1200
    with pytest.raises(LimitError):
        unit.set_speed(pan=2500)                           # above the configured upper speed


def test_a_setting_the_unit_refuses_fails_the_bring_up_naming_it(start_sim, opened):
    h = start_sim("flir-ptu", "tcp")
    with pytest.raises(Exception) as e:
        opened(h, upper_speed=9000)                       # the motor's top speed is 3000
    assert "PU9000" in str(e.value) and "3000" in str(e.value)


# ---------------------------------------------------------------------------- step modes
def test_a_step_mode_changes_the_resolution_and_keeps_the_true_angle(start_sim, opened):
    h = start_sim("flir-ptu", "tcp")
    unit = opened(h)
    assert unit.motor_settings()["pan"]["step_mode"] == "half"
    unit.move_to(1000, -200)
    unit.wait(10)
    angles = h.sim.head.angles()

    unit.set_step_mode(pan="eighth", tilt="quarter")
    assert unit.position() == (4000, -400)
    r = unit.resolution()
    assert math.isclose(math.degrees(r.pan) * 3600, D46_ARCSEC / 4, rel_tol=1e-6)
    assert math.isclose(math.degrees(r.tilt) * 3600, D46_ARCSEC / 2, rel_tol=1e-6)
    assert unit.limits().pan == (-12360, 12360) and unit.limits().tilt == (-1814, 1208)
    assert h.sim.head.angles() == pytest.approx(angles, abs=1e-12)     # nothing moved

    # one count is now an eighth step: the head turns by a quarter of a half step
    unit.move_to(4001, -400)
    unit.wait(10)
    pan_now = h.sim.head.angles()[0]
    assert pan_now - angles[0] == pytest.approx(h.rig.head.pan_scale / 4, rel=1e-9)
    assert unit.motor_settings()["tilt"]["step_mode"] == "quarter"
    with pytest.raises(LimitError):
        unit.move_to(pan=12361)                           # the limits in force follow the mode

    # the mode is the unit's (a fresh connection sees it) and a reopened driver reads the new resolution
    unit.close()
    assert raw(h, b"WP", b"PR", b"PP") == [b"* E", f"* {D46_ARCSEC / 4:.10g}".encode(), b"* 4001"]


def test_a_configured_step_mode_is_put_on_the_unit_at_bring_up(start_sim, opened):
    h = start_sim("flir-ptu", "tcp")
    unit = opened(h, step_mode="eighth", acceleration=24000)
    assert math.isclose(math.degrees(unit.resolution().pan) * 3600, D46_ARCSEC / 4, rel_tol=1e-6)
    assert unit.limits().pan == (-12360, 12360)
    assert unit.motor_settings()["pan"] == {"step_mode": "eighth", "base_speed": 4000, "upper_speed": 12000,
                                            "acceleration": 24000}


# ---------------------------------------------------------------------------- user limits
def test_the_configured_limits_become_the_units_own(start_sim, opened):
    h = start_sim("flir-ptu", "tcp")
    config_limits = {"pan_steps": [-1000, 1500], "tilt_steps": [-300, 200]}
    config = h.head_config()
    config["limits"] = config_limits
    config["options"] = {"user_limits": True}
    unit = open_unit(config, open=True)
    try:
        assert unit.limit_mode == "U"
        assert unit.limits().pan == (-1000, 1500) and unit.limits().tilt == (-300, 200)
        with pytest.raises(LimitError):
            unit.move_to(pan=1501)
    finally:
        unit.close()
    # the unit itself refuses what the service would, whoever drives it
    replies = raw(h, b"L", b"PNU", b"TXU", b"PP1501", b"PP1500")
    assert b"USER" in replies[0] and replies[1:3] == [b"* -1000", b"* 200"]
    assert replies[3].startswith(b"! Maximum allowable Pan position is 1500") and replies[4] == b"*"


def test_user_limits_without_configured_limits_are_refused_at_load(tmp_path):
    from pantilt_service.config_file import load_config
    path = tmp_path / "service.toml"
    path.write_text('[[heads]]\nid = "a"\nprotocol = "flir-ptu"\nport = "socket://127.0.0.1:1"\n'
                    '[heads.options]\nuser_limits = true\n')
    with pytest.raises(ConfigError) as e:
        load_config(path)
    assert e.value.key == "heads[0].options.user_limits" and "heads[0].limits gives none" in str(e.value)


# ---------------------------------------------------------------------------- the calibration's step maps
def test_a_calibration_follows_a_step_mode_change_and_nothing_else():
    from calibration.result import at_resolution, validate_result
    from drivers.unit import Resolution
    half = math.radians(D46_ARCSEC / 3600)
    made = {"pan": {"scale": half * 1.001, "offset": 0.01}, "tilt": {"scale": -half, "offset": -0.02},
            "unit_resolution": {"pan": half, "tilt": half}}
    eighth = at_resolution(made, Resolution(half / 4, half / 2))           # pan eighth, tilt quarter
    assert eighth["pan"] == {"scale": pytest.approx(half * 1.001 / 4, rel=1e-12), "offset": 0.01}
    assert eighth["tilt"] == {"scale": pytest.approx(-half / 2, rel=1e-12), "offset": -0.02}
    assert eighth["rescaled_from"]["pan_scale"] == half * 1.001 and made["pan"]["scale"] == half * 1.001
    assert at_resolution(made, Resolution(half, half)) is made
    assert at_resolution(made, Resolution(half * 0.9, half)) is made      # another unit: not a step mode
    assert at_resolution({k: v for k, v in made.items() if k != "unit_resolution"}, Resolution(half / 4, half)) \
        == {k: v for k, v in made.items() if k != "unit_resolution"}
    with pytest.raises(ConfigError) as e:
        validate_result({**_valid_result(), "unit_resolution": {"pan": 2.0, "tilt": half}})
    assert e.value.key == "unit_resolution.pan"


def _valid_result() -> dict:
    import json

    from calibration.result import result_from_model
    from drivers.sim.rig import load_rig
    from tests.drivers.conftest import RIG_FILES
    model = load_rig(RIG_FILES["flir-ptu"]).model()
    return json.loads(json.dumps(result_from_model(model, rms_px=0.1, stations=20),
                                 default=lambda o: o.tolist() if hasattr(o, "tolist") else float(o)))
