"""The rig file: every key honoured, unknown keys and nonsense refused by name."""

import copy
import math
import tomllib

import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

from calibration.errors import ConfigError
from drivers.sim.rig import load_rig, rig_from_mapping
from tests.conftest import RIGS

BASE = tomllib.loads((RIGS / "ptu-d46.toml").read_text())


def with_change(path, value):
    data = copy.deepcopy(BASE)
    *parents, leaf = path.split(".")
    t = data
    for p in parents:
        t = t.setdefault(p, {})
    if value is KeyError:
        del t[leaf]
    else:
        t[leaf] = value
    return data


def test_example_rigs_load_and_are_honoured():
    rig = load_rig(RIGS / "ptu-d46.toml")
    assert rig.camera.width == 1280 and rig.camera.K[0, 0] == 1100.0
    assert rig.head.pan_limits == (-3090, 3090) and rig.head.tilt_limits == (-907, 604)
    assert rig.head.nominal_resolution_arcsec == pytest.approx(185.1428)
    assert rig.board.squares == (14, 10) and rig.board.dictionary == "DICT_5X5_250"
    assert np.allclose(rig.T_tilt_cam[:3, 3], [0.02, -0.01, 0.03])
    pelco = load_rig(RIGS / "pelco-d.toml")
    assert pelco.head.protocol == "pelco-d" and pelco.head.address == 1
    assert pelco.head.nominal_resolution_arcsec == 36.0


@pytest.mark.parametrize("path,value,named", [
    ("camera.colour", 1, "camera.colour"),
    ("head.pan_scael", 1e-3, "head.pan_scael"),
    ("faults.drop", 0.1, "faults.drop"),
    ("board.size", 3, "board.size"),
    ("extra", {}, "extra"),
])
def test_unknown_keys_are_named(path, value, named):
    with pytest.raises(ConfigError) as e:
        rig_from_mapping(with_change(path, value))
    assert named in str(e.value) and e.value.key == named


@pytest.mark.parametrize("path,value,named", [
    ("camera.K", [[-1100.0, 0, 645], [0, 1100.0, 478], [0, 0, 1]], "camera.K"),
    ("camera.K", [[1100.0, 0], [0, 1100.0]], "camera.K"),
    ("camera.width", 0, "camera.width"),
    ("camera.noise", -1.0, "camera.noise"),
    ("head.pan_limits", [3090, -3090], "head.pan_limits"),
    ("head.tilt_limits", [10, 10], "head.tilt_limits"),
    ("head.pan_scale", -1e-3, "head.pan_scale"),
    ("head.protocol", "pelco-p", "head.protocol"),
    ("head.max_speed", 0, "head.max_speed"),
    ("head.address", 300, "head.address"),
    ("head.pan_scale", KeyError, "head.pan_scale"),
    ("T_tilt_cam.rotvec", [1.0, 2.0], "T_tilt_cam.rotvec"),
    ("T_base_world.R", [[1, 0, 0], [0, 2, 0], [0, 0, 1]], "T_base_world.R"),
    ("faults.drop_rate", 1.5, "faults.drop_rate"),
    ("board.type", "circles", "board.type"),
    ("board.marker_length", 0.2, "board.marker_length"),
])
def test_nonsense_values_are_refused_by_name(path, value, named):
    data = with_change(path, value)
    if path == "T_base_world.R":
        del data["T_base_world"]["rotvec"]
    with pytest.raises(ConfigError) as e:
        rig_from_mapping(data)
    assert named in str(e.value)


def test_board_outside_every_view_is_refused():
    data = with_change("T_base_world.t", [-0.7, -50.0, 0.5])  # far behind the head at every pan
    data["head"]["pan_limits"] = [-100, 100]
    with pytest.raises(ConfigError) as e:
        rig_from_mapping(data)
    assert "outside every view" in str(e.value)


def test_bad_toml_and_missing_file_are_clear(tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text("[camera\nwidth = 3")
    with pytest.raises(ConfigError, match="not valid TOML"):
        load_rig(bad)
    with pytest.raises(ConfigError, match="does not exist"):
        load_rig(tmp_path / "nope.toml")


scalars = st.one_of(st.none(), st.booleans(), st.integers(-10**6, 10**6), st.floats(allow_nan=True),
                    st.text(max_size=8), st.lists(st.floats(-10, 10), max_size=4))


@settings(max_examples=200, deadline=None)
@given(section=st.sampled_from(["camera", "head", "board", "faults", "T_tilt_cam", "T_base_world"]),
       key=st.sampled_from(["width", "height", "K", "dist", "noise", "blur", "protocol", "pan_scale",
                            "pan_limits", "tilt_limits", "max_speed", "acceleration", "address", "baudrate",
                            "squares", "square_length", "marker_length", "dictionary", "type", "drop_rate",
                            "latency_ms", "rotvec", "t", "junk"]),
       value=scalars)
def test_fuzzed_rigs_load_or_fail_with_config_error(section, key, value):
    data = copy.deepcopy(BASE)
    data.setdefault(section, {})[key] = value
    try:
        rig = rig_from_mapping(data)
    except ConfigError as e:
        assert str(e)
    else:
        assert rig.camera.K[0, 0] > 0 and rig.head.pan_limits[0] < rig.head.pan_limits[1]
        assert math.isfinite(rig.head.pan_scale)


# --------------------------------------------------------------------------- [head.options]
PELCO = tomllib.loads((RIGS / "pelco-d.toml").read_text())


def pelco_with(options):
    data = copy.deepcopy(PELCO)
    data["head"]["options"] = options
    return data


def test_pelco_head_options_are_read():
    rig = rig_from_mapping(pelco_with({"tilt_convention": "offset", "tilt_offset": 4500, "pan_direction": -1,
                                       "tilt_direction": -1, "replies": False}))
    ways = rig.head.options
    assert (ways.pan.direction, ways.tilt.direction, ways.tilt.kind, ways.tilt.offset) == (-1, -1, "offset", 4500)
    assert ways.replies == "none" and ways.silent
    assert rig.head.tilt_offset == 0.0            # head.tilt_offset stays the true angle at step 0
    plain = rig_from_mapping(copy.deepcopy(PELCO)).head.options
    assert (plain.pan.direction, plain.tilt.kind, plain.replies) == (1, "wrap", "general")


@pytest.mark.parametrize("options, named, says", [
    ({"colour": 1}, "head.options.colour", "pan_direction, tilt_direction, replies"),
    ({"max_speed": 5}, "head.options.max_speed", "takes tilt_convention"),      # the rig gives the truth in [head]
    ({"pan_direction": 0}, "head.options.pan_direction", "1 or -1"),
    ({"tilt_direction": True}, "head.options.tilt_direction", "1 or -1"),
    ({"tilt_convention": "upside-down"}, "head.options.tilt_convention", "'wrap'"),
    ({"tilt_offset": 100}, "head.options.tilt_offset", "only used with tilt_convention = 'offset'"),
    ({"tilt_convention": "offset", "tilt_offset": 1000}, "head.options.tilt_offset", "-1000..34999"),
    ({"replies": "sometimes"}, "head.options.replies", "true, false"),
    (5, "head.options", "must be a table"),
])
def test_bad_pelco_head_options_are_named(options, named, says):
    with pytest.raises(ConfigError, match=says) as e:
        rig_from_mapping(pelco_with(options))
    assert e.value.key == named and named in str(e.value)


def test_a_flir_rig_takes_no_head_options():
    with pytest.raises(ConfigError, match="flir-ptu unit takes no options") as e:
        rig_from_mapping(with_change("head.options", {"replies": False}))
    assert e.value.key == "head.options.replies"
