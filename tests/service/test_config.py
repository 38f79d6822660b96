"""The service configuration (spec section 3): every refusal names its key."""

import hashlib

import pytest
from hypothesis import given, settings, strategies as st

from calibration.board import BoardSpec
from calibration.errors import ConfigError
from pantilt_service.config import is_loopback
from pantilt_service.config_file import config_from_mapping, load_config

GOOD = """
[server]
host = "127.0.0.1"
port = 8001
database = "x.db"

[[heads]]
id = "ptu1"
protocol = "flir-ptu"
port = "socket://127.0.0.1:4001"
baudrate = 9600
camera = "http://127.0.0.1:8081/snapshot.png"

[heads.board]
type = "charuco"
squares = [12, 9]
square_length = 0.05
marker_length = 0.035
dictionary = "DICT_5X5_250"

[[heads]]
id = "pelco2"
protocol = "pelco-d"
port = "socket://127.0.0.1:4002"
address = 2
parity = "N"
timeout = 0.5

[heads.limits]
pan_steps = [-1000, 1000]

[[tokens]]
token = "0123456789abcdef-operator"
role = "operator"

[[tokens]]
token_sha256 = "%s"
role = "admin"
name = "lead"
""" % hashlib.sha256(b"admin-token-0123456789").hexdigest()


def _base():
    return {"heads": [{"id": "h", "protocol": "flir-ptu", "port": "socket://127.0.0.1:1"}]}


def test_good_file_loads(tmp_path):
    p = tmp_path / "c.toml"
    p.write_text(GOOD)
    c = load_config(p)
    assert c.server.port == 8001
    assert c.server.database == str(tmp_path / "x.db")   # relative to the file
    assert [h.id for h in c.heads] == ["ptu1", "pelco2"]
    ptu = c.head("ptu1")
    assert ptu.board == BoardSpec("charuco", (12, 9), 0.05, 0.035, "DICT_5X5_250")
    assert ptu.address == 1 and ptu.baudrate == 9600 and ptu.parity == "N" and ptu.timeout == 1.0
    pel = c.head("pelco2")
    assert pel.address == 2 and pel.timeout == 0.5 and pel.camera is None and pel.board == BoardSpec()
    assert pel.limits.pan_steps == (-1000, 1000) and pel.limits.tilt_steps is None
    assert [t.role for t in c.tokens] == ["operator", "admin"]
    assert c.tokens[1].digest() == hashlib.sha256(b"admin-token-0123456789").digest()
    assert c.tokens[0].digest() == hashlib.sha256(b"0123456789abcdef-operator").digest()
    assert "0123456789abcdef" not in repr(c.tokens)
    c.check_exposure("0.0.0.0")   # tokens present: may listen beyond loopback


def test_approach_steps_is_off_by_default_and_read_as_two_step_counts():
    head = config_from_mapping(_base()).heads[0]
    assert head.approach_steps is None and head.backlash_growth_deg == 0.05
    d = _base()
    d["heads"][0].update(approach_steps=[6, 0], backlash_growth_deg=0.1)
    head = config_from_mapping(d).heads[0]
    assert head.approach_steps == (6, 0) and head.backlash_growth_deg == 0.1


def test_default_depth_m_defaults_to_ten_metres_and_is_read():
    assert config_from_mapping(_base()).heads[0].default_depth_m == 10.0
    d = _base()
    d["heads"][0]["default_depth_m"] = 25
    assert config_from_mapping(d).heads[0].default_depth_m == 25.0


def test_unknown_head_lists_known(tmp_path):
    p = tmp_path / "c.toml"
    p.write_text(GOOD)
    with pytest.raises(ConfigError, match="ptu1, pelco2"):
        load_config(p).head("nope")


@pytest.mark.parametrize("mutate, key", [
    (lambda d: d.update(extra=1), "extra"),
    (lambda d: d.update(server={"hots": "x"}), "server.hots"),
    (lambda d: d.update(server={"port": 70000}), "server.port"),
    (lambda d: d.update(server={"port": "80"}), "server.port"),
    (lambda d: d["heads"][0].update(colour="red"), "heads[0].colour"),
    (lambda d: d["heads"][0].pop("id"), "heads[0].id"),
    (lambda d: d["heads"][0].update(id="a/b"), "heads[0].id"),
    (lambda d: d["heads"][0].pop("port"), "heads[0].port"),
    (lambda d: d["heads"][0].update(protocol="pelco-p"), "heads[0].protocol"),
    (lambda d: d["heads"][0].pop("protocol"), "heads[0].protocol"),
    (lambda d: d["heads"][0].update(address=0), "heads[0].address"),
    (lambda d: d["heads"][0].update(address=256), "heads[0].address"),
    (lambda d: d["heads"][0].update(address=True), "heads[0].address"),
    (lambda d: d["heads"][0].update(baudrate=0), "heads[0].baudrate"),
    (lambda d: d["heads"][0].update(baudrate=-9600), "heads[0].baudrate"),
    (lambda d: d["heads"][0].update(parity="X"), "heads[0].parity"),
    (lambda d: d["heads"][0].update(timeout=0), "heads[0].timeout"),
    (lambda d: d["heads"][0].update(camera=True), "heads[0].camera"),
    (lambda d: d["heads"][0].update(board={"type": "circles"}), "heads[0].board.type"),
    (lambda d: d["heads"][0].update(board={"squares": [2, 9]}), "heads[0].board.squares"),
    (lambda d: d["heads"][0].update(board={"sqares": [9, 9]}), "heads[0].board.sqares"),
    (lambda d: d["heads"][0].update(limits={"pan_steps": [5, 1]}), "heads[0].limits.pan_steps"),
    (lambda d: d["heads"][0].update(limits={"roll": [5, 1]}), "heads[0].limits.roll"),
    (lambda d: d["heads"][0].update(options={"tilt_direction": -1}), "heads[0].options.tilt_direction"),
    (lambda d: d["heads"][0].update(options={"unit_id": 0}), "heads[0].options.unit_id"),
    (lambda d: d["heads"][0].update(options=3), "heads[0].options"),
    (lambda d: d["heads"][0].update(protocol="pelco-d", options={"tilt_direction": 0}),
     "heads[0].options.tilt_direction"),
    (lambda d: d["heads"][0].update(protocol="pelco-d", options={"replies": "no"}), "heads[0].options.replies"),
    (lambda d: d["heads"][0].update(protocol="pelco-d", options={"tilt_offset": 9000}),
     "heads[0].options.tilt_offset"),
    (lambda d: d["heads"][0].update(protocol="pelco-d", options={"speed": 5}), "heads[0].options.speed"),
    (lambda d: d["heads"][0].update(default_depth_m=0), "heads[0].default_depth_m"),
    (lambda d: d["heads"][0].update(default_depth_m=-5.0), "heads[0].default_depth_m"),
    (lambda d: d["heads"][0].update(default_depth_m="far"), "heads[0].default_depth_m"),
    (lambda d: d["heads"][0].update(default_depth_m=float("inf")), "heads[0].default_depth_m"),
    (lambda d: d["heads"][0].update(approach_steps=[5]), "heads[0].approach_steps"),
    (lambda d: d["heads"][0].update(approach_steps=[5, -1]), "heads[0].approach_steps"),
    (lambda d: d["heads"][0].update(approach_steps=[5, 2.5]), "heads[0].approach_steps"),
    (lambda d: d["heads"][0].update(approach_steps=[True, 5]), "heads[0].approach_steps"),
    (lambda d: d["heads"][0].update(approach_steps=[5, 10 ** 9]), "heads[0].approach_steps"),
    (lambda d: d["heads"][0].update(backlash_growth_deg=0), "heads[0].backlash_growth_deg"),
    (lambda d: d["heads"][0].update(backlash_growth_deg="a lot"), "heads[0].backlash_growth_deg"),
    (lambda d: d["heads"].append(dict(d["heads"][0])), "heads[1].id"),
    (lambda d: d.update(heads={"id": "x"}), "heads"),
    (lambda d: d.update(tokens={"token": "a" * 20, "role": "viewer"}), "tokens"),
    (lambda d: d.update(tokens=[{"role": "admin"}]), "tokens[0].token"),
    (lambda d: d.update(tokens=[{"token": "a" * 20, "token_sha256": "0" * 64, "role": "admin"}]), "tokens[0].token"),
    (lambda d: d.update(tokens=[{"token": "a" * 20, "role": "root"}]), "tokens[0].role"),
    (lambda d: d.update(tokens=[{"token": "a" * 20}]), "tokens[0].role"),
    (lambda d: d.update(tokens=[{"token": "short", "role": "viewer"}]), "tokens[0].token"),
    (lambda d: d.update(tokens=[{"token_sha256": "zz", "role": "viewer"}]), "tokens[0].token_sha256"),
    (lambda d: d.update(tokens=[{"token": "a" * 20, "role": "viewer"}, {"token": "a" * 20, "role": "admin"}]),
     "tokens[1]"),
    (lambda d: d.update(tokens=[{"token": "a" * 20, "role": "viewer", "secret": 1}]), "tokens[0].secret"),
])
def test_refusals_name_the_key(mutate, key):
    d = _base()
    mutate(d)
    with pytest.raises(ConfigError) as e:
        config_from_mapping(d)
    assert e.value.key == key
    assert key.split(".")[-1].split("[")[0] in str(e.value)


def test_head_options_are_the_drivers_and_reach_it():
    """spec section 7: [heads.options], passed through to the driver; its own keys only."""
    from drivers.registry import open_unit
    d = _base()
    d["heads"].append({"id": "p", "protocol": "pelco-d", "port": "socket://127.0.0.1:2", "address": 3,
                       "options": {"tilt_convention": "offset", "tilt_offset": 9000, "pan_direction": -1,
                                   "tilt_direction": 1, "replies": False, "max_speed": 5000}})
    d["heads"][0]["options"] = {"unit_id": 7, "retries": 1}
    c = config_from_mapping(d)
    assert c.head("h").options == {"unit_id": 7, "retries": 1}
    assert c.head("p").options["replies"] is False and c.head("p").options["pan_direction"] == -1
    assert config_from_mapping(_base()).head("h").options == {}
    pelco = open_unit(c.head("p"))                 # unopened: nothing listens at that port
    assert (pelco.replies, pelco.max_speed, pelco.position_source) == ("none", 5000.0, "unknown")
    assert pelco.health().extra["pan_direction"] == -1 and pelco.health().extra["tilt_offset"] == 9000
    assert open_unit(c.head("h")).address == 7 and open_unit(c.head("h")).retries == 1


def test_an_unknown_option_names_the_key_and_what_the_protocol_takes():
    d = _base()
    d["heads"][0].update(protocol="pelco-d", options={"tilt_convension": "wrap"})
    with pytest.raises(ConfigError) as e:
        config_from_mapping(d)
    assert e.value.key == "heads[0].options.tilt_convension"
    assert "heads[0].options.tilt_convension" in str(e.value) and "pelco-d unit takes tilt_convention" in str(e.value)
    d["heads"][0].update(protocol="flir-ptu", options={"replies": False})
    with pytest.raises(ConfigError, match="flir-ptu unit takes unit_id, retries, confirm, reset_timeout"):
        config_from_mapping(d)


def test_token_never_in_error_message():
    d = _base()
    d["tokens"] = [{"token": "supersecret-token-value", "role": "wizard"}]
    with pytest.raises(ConfigError) as e:
        config_from_mapping(d)
    assert "supersecret" not in str(e.value)


def test_bad_files(tmp_path):
    with pytest.raises(ConfigError, match="does not exist"):
        load_config(tmp_path / "missing.toml")
    p = tmp_path / "bad.toml"
    p.write_text("[server\nhost=1")
    with pytest.raises(ConfigError, match="not valid TOML"):
        load_config(p)


def test_loopback_only_without_tokens():
    c = config_from_mapping(_base())
    c.check_exposure("127.0.0.1")
    c.check_exposure("::1")
    c.check_exposure("localhost")
    with pytest.raises(ConfigError) as e:
        c.check_exposure("0.0.0.0")
    assert e.value.key == "server.host"
    assert is_loopback("127.0.0.2") and not is_loopback("192.168.1.4") and not is_loopback("example.com")


@settings(max_examples=150, deadline=None)
@given(st.dictionaries(st.text(min_size=1, max_size=8),
                       st.one_of(st.integers(), st.text(max_size=5), st.booleans(), st.none().map(lambda _: []),
                                 st.lists(st.integers(), max_size=3)), max_size=4))
def test_random_head_tables_refused_cleanly(table):
    # any random table is either a valid head or a ConfigError: never another exception
    try:
        config_from_mapping({"heads": [table]})
    except ConfigError:
        pass
