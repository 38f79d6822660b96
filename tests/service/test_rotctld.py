"""The rotator door (spec section 14) on the real app and a simulated FLIR head over TCP, driven by
hamlib's own client (Debian's ``rotctl``, model 2 = NET rotctl) and held against hamlib's own daemon
(``rotctld -m 1``, the dummy rotator) for the shape of every reply."""

from __future__ import annotations

import re
import shutil
import socket
import subprocess
import time

import numpy as np
import pytest

from pantilt_service.config import RotctldConfig
from pantilt_service.rotctld.door import RotctldDoor
from tests.service.conftest import Live, SimPool, make_config, truth_result
from tests.truth import projected_truth

ROTCTL = shutil.which("rotctl") or "rotctl"      # Debian's libhamlib-utils: `make test` installs it
ROTCTLD = shutil.which("rotctld") or "rotctld"


@pytest.fixture(scope="module")
def head(tmp_path_factory):
    from pantilt_service.app import create_app
    pool = SimPool()
    sim = pool("flir-ptu")
    live = Live(create_app(make_config([sim], ids=["ptu1"]), store_path=tmp_path_factory.mktemp("rot") / "p.db"))
    live.wait_connected("ptu1")
    r = live.client.put("/heads/ptu1/calibration", json=truth_result(sim, "ptu1"))
    assert r.status_code == 200, r.text
    door = RotctldDoor(live.app.state.control, RotctldConfig(head="ptu1", port=0), max_clients=4).start()
    live.sim, live.door = sim, door
    try:
        yield live
    finally:
        door.stop()
        live.stop()
        pool.close()


@pytest.fixture(scope="module")
def hamlib():
    """hamlib's own rotctld with its dummy rotator: the reference for the replies' shapes."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    proc = subprocess.Popen([ROTCTLD, "-m", "1", "-T", "127.0.0.1", "-t", str(port)],
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    end = time.monotonic() + 10
    while time.monotonic() < end:
        try:
            socket.create_connection(("127.0.0.1", port), 0.2).close()
            break
        except OSError:
            time.sleep(0.05)
    yield port
    proc.kill()
    proc.wait()


def talk(port: int, lines: list[str], wait_s: float = 2.0) -> list[bytes]:
    """Each line's reply on one connection: read until a reply looks complete (RPRT, done, or values)."""
    out = []
    with socket.create_connection(("127.0.0.1", port), 5) as s:
        s.settimeout(0.3)
        for line in lines:
            s.sendall(line.encode() + b"\n")
            data, end = b"", time.monotonic() + wait_s
            while time.monotonic() < end:
                try:
                    chunk = s.recv(4096)
                except socket.timeout:
                    if data:
                        break
                    continue
                if not chunk:
                    break
                data += chunk
                if data.endswith(b"\n") and (b"RPRT" in data or data.endswith(b"done\n")):
                    break
            out.append(data)
    return out


def shape(reply: bytes) -> str:
    return re.sub(rb"-?\d+(\.\d+)?", b"#", reply).decode()


def rotctl(port: int, *args: str) -> subprocess.CompletedProcess:
    return subprocess.run([ROTCTL, "-m", "2", "-r", f"127.0.0.1:{port}", *args], capture_output=True, text=True,
                          timeout=30)


def wait_idle(live, timeout=15.0):
    end = time.monotonic() + timeout
    time.sleep(0.2)
    while time.monotonic() < end:
        if not live.client.get("/heads/ptu1").json()["moving"]:
            return
        time.sleep(0.05)
    raise AssertionError("the head is still moving")


def board_centre_px(live) -> np.ndarray:
    """Where the head's true pose puts the board's middle in its image (the rig's truth, not our model)."""
    rig = live.sim.rig
    w, h = rig.board.size
    ps, ts = live.sim.true_steps()
    return projected_truth(rig, [[w / 2, h / 2, 0.0]], ps, ts)[0]


def test_replies_have_the_shapes_of_hamlibs_own_rotctld(head, hamlib):
    lines = ["p", "+p", "|p", "P 10 20", "+P 10 20", "S", "K", "\\dump_state", "P abc 1", "+\\get_pos"]
    ours, theirs = talk(head.door.port, lines), talk(hamlib, lines)
    for line, a, b in zip(lines, ours, theirs):
        if line == "+\\get_pos" and not b:
            continue   # hamlib 4.5 answers nothing to an extended long command; ours answers as to +p
        assert shape(a) == shape(b), (line, a, b)
    info_ours, info_theirs = talk(head.door.port, ["_"])[0], talk(hamlib, ["_"])[0]
    assert info_ours.count(b"\n") == info_theirs.count(b"\n") == 1 and b"ptu1" in info_ours
    wait_idle(head)


def test_rotctl_sets_and_reads_a_position_and_azimuth_turns_the_view_clockwise(head):
    assert rotctl(head.door.port, "P", "0", "0").returncode == 0
    wait_idle(head)
    x0, y0 = board_centre_px(head)
    r = rotctl(head.door.port, "P", "6", "4")
    assert r.returncode == 0, r.stderr
    wait_idle(head)
    r = rotctl(head.door.port, "p")
    az, el = (float(v) for v in r.stdout.split())
    res = head.client.get("/heads/ptu1").json()["limits"]["resolution_deg"]
    assert az == pytest.approx(6.0, abs=res["pan"] + 0.01) and el == pytest.approx(4.0, abs=res["tilt"] + 0.01)
    # the physics, from the rig's truth: turning clockwise (right) and up moves the scene left and down
    x1, y1 = board_centre_px(head)
    assert x1 < x0 - 20 and y1 > y0 + 20, ((x0, y0), (x1, y1))


def test_stop_halts_a_move_at_once_and_refusals_move_nothing(head):
    assert rotctl(head.door.port, "P", "0", "0").returncode == 0
    wait_idle(head)
    before = head.sim.true_steps()
    # beyond the tilt limit: refused by the core, as hamlib's own "invalid parameter"
    assert talk(head.door.port, ["P 0 -89"])[0] == b"RPRT -1\n"
    assert talk(head.door.port, ["P 0 nope", "Z", "M 3 50"]) == [b"RPRT -1\n"] * 3
    time.sleep(0.3)
    assert head.sim.true_steps() == before
    # a long slew, stopped right after it began
    replies = talk(head.door.port, ["P 120 0", "S"])
    assert replies == [b"RPRT 0\n", b"RPRT 0\n"]
    wait_idle(head)
    pan_deg = head.client.get("/heads/ptu1").json()["pan"]["deg"]
    assert abs(pan_deg) < 60, pan_deg   # it stopped on the way, far from 120


def test_clients_are_bounded_and_a_bad_line_closes_only_its_own(head):
    silent = [socket.create_connection(("127.0.0.1", head.door.port)) for _ in range(4)]
    try:
        time.sleep(0.2)
        extra = socket.create_connection(("127.0.0.1", head.door.port))
        extra.settimeout(2)
        assert extra.recv(10) == b""      # the fifth is closed at once
        extra.close()
    finally:
        for s in silent:
            s.close()
    time.sleep(0.2)
    with socket.create_connection(("127.0.0.1", head.door.port), 5) as s:
        s.sendall(b"p" * 1000 + b"\n")
        s.settimeout(2)
        assert s.recv(100) == b""          # no client of this protocol sends such a line
    assert talk(head.door.port, ["p"])[0].count(b"\n") == 2
    # quitting, with an extended prefix too, ends the connection without an answer (it was RPRT -7, "a bug")
    for quit_line in (b"q\n", b"+q\n", b";\\quit\n"):
        with socket.create_connection(("127.0.0.1", head.door.port), 5) as s:
            s.sendall(quit_line)
            s.settimeout(2)
            assert s.recv(100) == b"", quit_line
