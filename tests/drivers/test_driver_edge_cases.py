"""Regression tests from a correctness review of drivers/: each shows one bug, against the simulator over TCP."""

from __future__ import annotations

import threading
import time

import pytest

from drivers.errors import PanTiltError, UnavailableError
from drivers.pelco_d.unit import PelcoDUnit
from drivers.registry import open_unit
from drivers.sim.simulator import Simulator
from drivers.transport import Transport

PELCO_LIMITS = {"pan": [-17000, 17000], "tilt": [-4500, 3000]}      # drivers/sim/rigs/pelco-d.toml


def _served(url: str) -> bool:
    """Whether a fresh client on ``url`` gets answers (the simulator serves one client at a time)."""
    u = PelcoDUnit(Transport(url, timeout=0.5), address=1, limits=PELCO_LIMITS)
    try:
        u.open()
        u.position()
        return True
    except PanTiltError:
        return False
    finally:
        u.close()


def test_failed_opens_of_a_shared_port_leave_no_reference_behind(start_sim):
    # A head whose device server is down at start-up is opened again and again (the service
    # retries with backoff). Each failed open must not count as a user of the shared port,
    # or the unit's close() never really closes it and the port stays taken.
    h = start_sim("pelco-d", "tcp")
    port = int(h.url.rsplit(":", 1)[1])
    h.sim.close()                                      # nothing listens: opens are refused
    unit = open_unit(h.head_config(), limits=PELCO_LIMITS)
    for _ in range(3):
        with pytest.raises(UnavailableError):
            unit.open()
    sim = Simulator(h.rig)
    sim.start_tcp("127.0.0.1", port)                   # the device server is back
    try:
        unit.open()
        assert unit.position() == (0, 0)
        unit.close()
        assert not unit.transport.connected, "close() left the shared port open"
        assert _served(h.url)
    finally:
        unit.close()
        sim.close()


def test_close_while_another_thread_polls_does_not_reopen_the_port(start_sim):
    # The service closes a unit while its poller is mid-command: the poller's retry must not
    # reopen the port behind close(), leaking a connection that nobody will ever close.
    h = start_sim("pelco-d", "tcp")
    for trial in range(6):                             # the close lands at a different point each time
        t = Transport(h.url, timeout=0.5)
        unit = PelcoDUnit(t, address=1, limits=PELCO_LIMITS)
        unit.open()
        stop = threading.Event()
        errors: list[Exception] = []

        def poll():
            while not stop.is_set():
                try:
                    unit.position()
                except PanTiltError as e:
                    errors.append(e)
                    return

        th = threading.Thread(target=poll)
        th.start()
        try:
            time.sleep(0.1 + 0.011 * trial)
            unit.close()
            th.join(3.0)
            assert not th.is_alive()
            assert not t.connected, f"trial {trial}: a retry reopened the port after close()"
            assert errors and isinstance(errors[0], UnavailableError)
        finally:
            stop.set()
            th.join(3.0)
            t.close()
    assert _served(h.url)


def test_pelco_late_position_reply_is_not_taken_for_a_commands_general_reply(start_sim):
    # A position query times out (the unit answers late), and the next command's checksum
    # happens to be the query reply's opcode: FF 01 00 59 (the first four bytes of the late
    # pan reply FF 01 00 59 MSB LSB CK) then reads as that command's general reply with
    # alarm 0, and the unit's real answer, here its refusal (alarm 0x01), is lost.
    from drivers.errors import CommandTimeout
    from drivers.pelco_d import codec as c
    h = start_sim("pelco-d", "tcp", faults={"latency_ms": 300})
    unit = PelcoDUnit(Transport(h.url, timeout=1.0), address=1, retries=0)   # default limits: wider than the rig's
    unit.open()
    try:
        target = 17354                               # beyond the rig's 17000: the unit refuses it
        assert c.set_pan_position(1, target)[6] == c.PAN_REPLY
        unit.timeout = 0.15                          # shorter than the unit's latency
        with pytest.raises(CommandTimeout):
            unit.position()
        unit.timeout = 1.0
        unit.move_to(pan=target)
        assert unit.health().extra["alarm"] == 0x01, "a late pan reply was paired with the set-pan command"
        assert h.sim.head.steps()[0] == pytest.approx(0)
    finally:
        unit.close()


def test_pelco_codec_tells_a_late_position_reply_from_a_general_reply():
    from drivers.pelco_d import codec as c
    cmd = c.set_pan_position(1, 17354)                # checksum 0x59, the pan reply's opcode
    late = c.position_reply(1, c.PAN_REPLY, 0)        # FF 01 00 59 00 00 5A
    mine = c.general_reply(1, cmd[6])                 # FF 01 00 59
    assert mine == late[:4]
    assert c.decode_reply(late[:4], cmd) == (0, None)                      # can't tell yet
    assert c.decode_reply(late, cmd) == (7, None)                          # a whole late reply: skipped
    assert c.decode_reply(late + mine, cmd) == (7, None)
    assert c.decode_reply(mine, cmd, final=True) == (4, c.GeneralReply(1, 0))   # nothing followed: ours
    assert c.decode_reply(c.general_reply(1, cmd[6], 1), cmd) == (4, c.GeneralReply(1, 1))


@pytest.mark.parametrize("bad", [True, float("nan"), float("inf"), "0.1"])
def test_move_to_angles_refuses_bool_nonfinite_and_text_before_sending(start_sim, bad):
    # move_to_angles(pan=True) moved the head by 1 radian (bool is an int), NaN and inf
    # raised a bare ValueError/OverflowError from round(), text a TypeError: none of them
    # a PanTiltError naming the axis, and the bool one a move the caller didn't ask for.
    from drivers.errors import LimitError
    h = start_sim("flir-ptu", "tcp")
    unit = open_unit(h.head_config(), open=True)
    try:
        sent = len([f for f in unit.frames.recent() if f.direction == "tx"])
        with pytest.raises(LimitError) as e:
            unit.move_to_angles(pan=bad, tilt=0.0)
        assert e.value.axis == "pan"
        assert len([f for f in unit.frames.recent() if f.direction == "tx"]) == sent
        time.sleep(0.1)
        assert h.sim.head.steps() == pytest.approx((0, 0))
    finally:
        unit.close()


def test_flir_open_twice_then_close_releases_the_shared_port(start_sim):
    # open() on a FLIR unit that is already open (the service re-opens a unit whose health
    # says disconnected) took a second reference on the shared port: close() then left it open.
    h = start_sim("flir-ptu", "tcp")
    unit = open_unit(h.head_config())
    unit.open()
    unit.open()
    assert unit.position() == (0, 0)
    unit.close()
    assert not unit.t.connected, "close() after a second open() left the shared port open"
    other = open_unit(h.head_config(), open=True)    # the simulator serves one client at a time
    try:
        assert other.position() == (0, 0)
    finally:
        other.close()


def test_flir_bring_up_that_fails_after_a_reopen_is_redone_before_the_next_command(start_sim):
    # After a reopen the unit's modes must be set again (ED, FT, speeds) and its state re-read
    # before anything else goes out. When that bring-up itself failed (the unit didn't answer),
    # the retry of the caller's command skipped it and sent the command into unknown modes.
    h = start_sim("flir-ptu", "tcp")
    unit = open_unit(h.head_config(timeout=0.3), open=True)
    try:
        h.sim.rig.faults.drop_rate = 1.0             # the unit's answers are lost ...
        for link in list(h.sim.links):
            link.close()                             # ... on the link that replaces this one
        with pytest.raises(PanTiltError):
            unit.position()
        h.sim.rig.faults.drop_rate = 0.0
        t0 = time.time()
        assert unit.position() == (0, 0)
        sent = [f.data.strip() for f in unit.frames.recent() if f.direction == "tx" and f.time >= t0]
        assert sent[:2] == [b"ED", b"FT"], f"sent {sent[:4]} before bringing the unit into its modes"
    finally:
        h.sim.rig.faults.drop_rate = 0.0
        unit.close()


def test_flir_relative_move_whose_ok_is_garbled_into_an_error_is_not_reported_refused(start_sim):
    # The unit executes PO200 and answers "*"; the line garbles the star into "!" (one corrupted
    # byte: the protocol has no checksum). The driver said "the unit refused PO200" while the head
    # moved 200 steps: a caller that retries the refused relative move then moves it twice.
    h = start_sim("flir-ptu", "tcp")
    unit = open_unit(h.head_config(), open=True)
    engine = h.sim.engine
    real = engine._execute

    def garble_po(cmd):
        reply = real(cmd)
        if cmd.name == "PO" and cmd.argument is not None:
            return b"!" + reply[1:]                  # "*\r\n" as it arrives after the corruption
        return reply

    engine._execute = garble_po
    try:
        unit.move_by(pan=200)                        # happened: no refusal
        assert unit.wait(10) == (200, 0)
        assert unit.health().extra["relative_verified"] == 1
    finally:
        engine._execute = real
        unit.close()


@pytest.mark.parametrize("protocol", ["flir-ptu", "pelco-d"])
def test_numpy_step_counts_are_numbers(start_sim, protocol):
    # calibration.reposition.solve_batch returns int64 arrays; a target taken from one was
    # refused as "must be a whole number of steps, not np.int64(300)".
    import numpy as np
    h = start_sim(protocol, "tcp")
    unit = open_unit(h.head_config(), open=True)
    try:
        unit.move_to(np.int64(300), np.int32(-100))
        assert unit.wait(10) == (300, -100)
        unit.move_by(np.int64(50), np.int64(0))
        assert unit.wait(10) == (350, -100)
        unit.velocity(np.int64(0), np.int64(0))
        with pytest.raises(PanTiltError):
            unit.move_to(np.bool_(True), None)       # a flag is no step count
    finally:
        unit.close()


def test_sim_velocity_beyond_a_user_limit_does_not_run_backwards(start_sim):
    # Simulator: in velocity mode with soft limits on, PS<n> was a position move to the bound in
    # n's direction; with the head already past that bound (user limits set after it got there)
    # a positive velocity drove it the other way. A unit has nowhere to go: it stays.
    h = start_sim("flir-ptu", "tcp")
    unit = open_unit(h.head_config(), open=True)
    try:
        unit.move_to(1000, 0)
        assert unit.wait(10) == (1000, 0)
        h.sim.engine.axes["pan"].user = (-3090, 100)
        h.sim.engine.limit_mode = "U"
        unit.velocity(pan=500, tilt=0)
        time.sleep(0.5)
        assert h.sim.head.steps()[0] == pytest.approx(1000), "a positive velocity moved the head negative"
        unit.velocity(pan=-500, tilt=0)              # back towards (and into) the limits: allowed
        time.sleep(0.3)
        assert h.sim.head.steps()[0] < 1000
    finally:
        unit.halt()
        unit.close()


@pytest.mark.parametrize("protocol", ["flir-ptu", "pelco-d"])
def test_halt_does_not_wait_behind_another_threads_retries(start_sim, protocol):
    # A poller whose queries time out (a slow line) retried each one while holding the port;
    # a halt queued behind it waited for every retry (and FLIR's resync drains) before going out.
    # Retries now give way to a waiting halt: it waits for one attempt at most.
    h = start_sim(protocol, "tcp")
    unit = open_unit(h.head_config(timeout=0.25), **({"limits": PELCO_LIMITS} if protocol == "pelco-d" else {}))
    unit.open()
    h.sim.rig.faults.latency_ms = 500                # from now on every reply comes after the timeout
    stop = threading.Event()

    def poll():
        while not stop.is_set():
            try:
                unit.position()
            except PanTiltError:
                pass

    th = threading.Thread(target=poll)
    th.start()
    try:
        time.sleep(0.4)                              # the poller is mid-retries
        t0 = time.time()
        try:
            unit.halt()
        except PanTiltError:
            pass                                     # its reply is late too; what matters is when it went out
        halt = b"H " if protocol == "flir-ptu" else bytes.fromhex("ff 01 00 00 00 00 01")
        sent = [f.time for f in unit.frames.recent() if f.direction == "tx" and f.data == halt and f.time >= t0]
        assert sent, "no halt was sent"
        assert sent[0] - t0 < 0.6, f"the halt waited {sent[0] - t0:.2f} s behind the poller's retries"
    finally:
        stop.set()
        th.join(10)
        unit.close()
