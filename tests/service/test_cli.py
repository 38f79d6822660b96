"""``pantilt move`` and ``pantilt status`` against the simulator over TCP (spec section 5)."""

import json
import math

import pytest

from pantilt_service.cli import main

PROTOCOLS = ["pelco-d", "flir-ptu"]


def _config_file(tmp_path, sim):
    p = tmp_path / "c.toml"
    p.write_text(f'''
[server]
database = "x.db"
[[heads]]
id = "h1"
protocol = "{sim.protocol}"
port = "{sim.url}"
baudrate = {sim.rig.head.baudrate}
address = {sim.rig.head.address}
timeout = 0.5
''')
    return p


@pytest.mark.parametrize("protocol", PROTOCOLS)
def test_move_and_status(protocol, sim_factory, tmp_path, capsys):
    sim = sim_factory(protocol, camera=False)
    cfg = _config_file(tmp_path, sim)
    assert main(["move", "--config", str(cfg), "--head", "h1", "--pan-steps", "300", "--tilt-steps", "-200"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert (out["pan"]["steps"], out["tilt"]["steps"]) == (300, -200)
    assert sim.true_steps() == pytest.approx((300, -200), abs=0.5)
    assert main(["move", "--config", str(cfg), "--head", "h1", "--pan", "5", "--tilt", "-2"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["pan"]["deg"] == pytest.approx(5, abs=0.06) and out["tilt"]["deg"] == pytest.approx(-2, abs=0.06)
    assert main(["move", "--config", str(cfg), "--head", "h1", "--pan-steps", "10", "--relative"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["pan"]["steps"] == out["target_steps"][0]
    assert main(["status", "--config", str(cfg), "--head", "h1"]) == 0
    st = json.loads(capsys.readouterr().out)
    assert st["pan"]["steps"] == out["pan"]["steps"] and st["move_status"] == "IDLE" and st["connected"]
    lo, hi = st["limits"]["pan_steps"]
    assert lo < hi and st["health"]["connected"] is True
    assert st["pan"]["deg"] == pytest.approx(math.degrees(st["pan"]["steps"] * math.radians(st["resolution_deg"]["pan"])),
                                             abs=1e-3)


@pytest.mark.parametrize("protocol", PROTOCOLS)
def test_move_refusals(protocol, sim_factory, tmp_path, capsys):
    sim = sim_factory(protocol, camera=False)
    cfg = _config_file(tmp_path, sim)
    before = sim.true_steps()
    assert main(["move", "--config", str(cfg), "--head", "h1", "--pan-steps", "99999999", "--tilt-steps", "0"]) == 1
    err = capsys.readouterr().err
    assert "pan" in err and "limit" in err and len(err.strip().splitlines()) == 1
    assert sim.true_steps() == before                      # nothing moved
    assert main(["move", "--config", str(cfg), "--head", "nope", "--pan-steps", "1"]) == 1
    assert "h1" in capsys.readouterr().err                 # lists the known heads
    assert main(["move", "--config", str(cfg), "--head", "h1"]) == 1
    assert "--pan" in capsys.readouterr().err
    assert main(["move", "--config", str(cfg), "--head", "h1", "--pan", "1", "--pan-steps", "1"]) == 1
    capsys.readouterr()


def test_unavailable_port_fails_clearly(tmp_path, capsys):
    import socket
    s = socket.socket()
    s.bind(("127.0.0.1", 0))
    port = s.getsockname()[1]
    s.close()   # nothing listens there now
    p = tmp_path / "c.toml"
    p.write_text(f'[[heads]]\nid = "h1"\nprotocol = "pelco-d"\nport = "socket://127.0.0.1:{port}"\ntimeout = 0.3\n')
    assert main(["status", "--config", str(p), "--head", "h1"]) == 1
    err = capsys.readouterr().err
    assert err.startswith("pantilt status:") and len(err.strip().splitlines()) == 1
