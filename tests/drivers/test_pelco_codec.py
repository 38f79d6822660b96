"""Pelco-D codec on byte strings: every example of reference/protocols.md sections 2 and 5.2."""

import pytest
from hypothesis import given, settings, strategies as st

from drivers.pelco_d import codec as c


def h(s: str) -> bytes:
    return bytes.fromhex(s.replace(":", " "))


# -- encoders against the reference's examples -----------------------------------------------

@pytest.mark.parametrize("frame, expected", [
    (c.stop(1), "FF 01 00 00 00 00 01"),
    (c.right(1, 0x20), "FF 01 00 02 20 00 23"),
    (c.left(1, 0x20), "FF 01 00 04 20 00 25"),
    (c.up(1, 0x20), "FF 01 00 08 00 20 29"),
    (c.down(1, 0x20), "FF 01 00 10 00 20 31"),
    (c.set_preset(1, 1), "FF 01 00 03 00 01 05"),
    (c.clear_preset(1, 1), "FF 01 00 05 00 01 07"),
    (c.goto_preset(1, 1), "FF 01 00 07 00 01 09"),
    (c.goto_preset(1, c.PRESET_ZERO_PAN), "FF 01 00 07 00 22 2A"),
    (c.set_pan_position(1, 9000), "FF 01 00 4B 23 28 97"),
    (c.set_tilt_position(1, 4500), "FF 01 00 4D 11 94 F3"),
    (c.query_pan(1), "FF 01 00 51 00 00 52"),
    (c.query_tilt(1), "FF 01 00 53 00 00 54"),
    (c.position_reply(1, c.PAN_REPLY, 9000), "FF 01 00 59 23 28 A5"),
    (c.position_reply(1, c.TILT_REPLY, 4500), "FF 01 00 5B 11 94 01"),
    (c.position_reply(1, c.PAN_REPLY, 0), "FF 01 00 59 00 00 5A"),
    (c.general_reply(1, 0x2A), "FF 01 00 2A"),
    (c.set_zero(1), "FF 01 00 49 00 00 4A"),
    (c.remote_reset(1), "FF 01 00 0F 00 00 10"),
])
def test_encoders_match_reference_bytes(frame, expected):
    assert frame == h(expected)


def test_diagonals_combine_direction_bits():
    assert c.pan_tilt(1, -5, 5)[3] == 0x0C        # up-left
    assert c.pan_tilt(1, 5, 5)[3] == 0x0A         # up-right
    assert c.pan_tilt(1, -5, -5)[3] == 0x14       # down-left
    assert c.pan_tilt(1, 5, -5)[3] == 0x12        # down-right
    assert c.pan_tilt(1, 0, 0) == c.stop(1)


def test_obs_ptz_checksum_bug_case():
    # obs-ptz #132: it sent ff:01:00:12:3f:3f:2d (sum % 100); the right checksum is 0x91
    assert c.pan_tilt(1, 0x3F, -0x3F) == h("ff:01:00:12:3f:3f:91")
    assert c.checksum(h("01 00 12 3f 3f")) == 0x91
    assert c.decode_command(h("ff:01:00:12:3f:3f:2d")) == (7, None)    # refused, nothing kept
    used, f = c.decode_command(h("ff:01:00:12:3f:3f:91"))
    assert used == 7 and (f.cmd2, f.data1, f.data2) == (0x12, 0x3F, 0x3F)


def test_turbo_is_pan_only_and_ranges_are_checked():
    assert c.right(1, c.TURBO)[4] == 0x40
    with pytest.raises(ValueError, match="tilt speed"):
        c.up(1, 0x40)
    with pytest.raises(ValueError, match="pan speed"):
        c.right(1, 0x41)
    with pytest.raises(ValueError, match="address"):
        c.stop(0)
    with pytest.raises(ValueError, match="address"):
        c.stop(256)
    with pytest.raises(ValueError, match="preset"):
        c.set_preset(1, 0)
    with pytest.raises(ValueError, match="pan position"):
        c.set_pan_position(1, 36000)
    with pytest.raises(ValueError, match="opcode"):
        c.extended(1, 0x4C)


def test_pelcodrs_example_decodes():
    used, f = c.decode_command(h("FF 0A 88 90 00 40 62"))
    assert used == 7 and f == c.Command(0x0A, 0x88, 0x90, 0x00, 0x40)
    assert f.kind == "move"


def test_kinds():
    assert c.decode_command(c.stop(1))[1].kind == "stop"
    assert c.decode_command(c.set_pan_position(3, 100))[1].kind == "set_pan"
    assert c.decode_command(c.query_tilt(3))[1].kind == "query_tilt"
    assert c.decode_command(c.right(3, 1))[1].kind == "move"


# -- decoders ---------------------------------------------------------------------------------

def test_command_decoder_waits_for_a_whole_frame():
    frame = c.set_pan_position(1, 9000)
    for k in range(7):
        assert c.decode_command(frame[:k]) == (0, None)
    assert c.decode_command(frame) == (7, c.Command(1, 0, 0x4B, 0x23, 0x28))


def test_command_decoder_resyncs_after_garbage():
    garbage = h("00 12 FF 01 00 4B 23 28 98 FF 07")       # a bad-checksum frame inside
    buf = garbage + c.query_pan(1) + c.stop(2)
    used, f = c.decode_command(buf)
    assert f == c.Command(1, 0, c.QUERY_PAN, 0, 0)
    assert used == len(garbage) + 7
    used2, f2 = c.decode_command(buf[used:])
    assert f2 == c.Command(2, 0, 0, 0, 0) and used2 == 7


def test_decoder_drops_garbage_without_a_sync():
    assert c.decode_command(h("01 02 03")) == (3, None)
    assert c.decode_command(h("01 02 FF 01")) == (2, None)     # keep the possible start


def test_extended_reply_decoder():
    reply = h("FF 01 00 59 23 28 A5")
    assert c.decode_reply(reply, c.query_pan(1)) == (7, c.Command(1, 0, 0x59, 0x23, 0x28))
    assert c.decode_reply(reply, c.query_pan(1))[1].value == 9000
    tilt = h("FF 01 00 5B 11 94 01")
    assert c.decode_reply(tilt, c.query_tilt(1))[1].value == 4500
    # a tilt reply is not the answer to a pan query: consumed whole and skipped
    assert c.decode_reply(tilt, c.query_pan(1)) == (7, None)


def test_extended_reply_skips_other_addresses_and_our_echo():
    other = c.position_reply(2, c.PAN_REPLY, 100)
    ours = c.position_reply(1, c.PAN_REPLY, 200)
    buf = c.query_pan(1) + other + ours
    used, f = c.decode_reply(buf, c.query_pan(1))
    assert used == len(buf) and f.address == 1 and f.value == 200


def test_general_reply_decoder():
    cmd = h("FF 01 00 07 00 22 2A")
    assert c.decode_reply(h("FF 01 00 2A"), cmd) == (4, c.GeneralReply(1, 0))
    # alarm 0x05 changes the checksum to 0x2F
    assert c.decode_reply(h("FF 01 05 2F"), cmd) == (4, c.GeneralReply(1, 5))
    assert c.decode_reply(h("FF 01 05 2A"), cmd) == (4, None)          # wrong: dropped (no sync left)
    assert c.decode_reply(h("FF 02 00 2A"), cmd) == (4, None)          # another address
    # our echoed command, then the reply
    assert c.decode_reply(cmd + h("FF 01 00 2A"), cmd) == (11, c.GeneralReply(1, 0))
    assert c.decode_reply(h("33 FF 01 00"), cmd) == (1, None)          # partial: wait


def test_decode_reply_refuses_a_bad_command():
    with pytest.raises(ValueError, match="not a valid"):
        c.decode_reply(b"", h("FF 01 00 51 00 00 53"))


# -- positions --------------------------------------------------------------------------------

def test_pan_wrap():
    assert c.wire_from_pan(-9000) == 27000
    assert c.wire_from_pan(17999) == 17999
    assert c.pan_from_wire(27000) == -9000
    assert c.pan_from_wire(18000) == 18000                          # (-18000, 18000]
    assert c.pan_from_wire(18001) == -17999
    assert c.pan_from_wire(18000, limits=(-18000, 17999)) == -18000
    # a full-turn-plus head: both readings inside, pick the nearest to a hint
    assert c.pan_from_wire(35000, limits=(-20000, 20000), near=16000) == -1000
    assert c.pan_from_wire(1000, limits=(-20000, 20000), near=-19000) == 1000
    assert c.pan_from_wire(19000, limits=(-20000, 20000), near=-16000) == -17000
    assert c.pan_from_wire(19000, limits=(-20000, 20000), near=16000) == 19000


@pytest.mark.parametrize("encode", [c.wire_from_pan, c.AxisConvention().wire_from_steps,
                                    c.AxisConvention("offset").wire_from_steps])
@pytest.mark.parametrize("value", [1000.7, -0.5])
def test_position_encoders_refuse_a_fraction_naming_it(encode, value):
    from drivers.errors import ConfigError
    with pytest.raises(ConfigError, match=rf"whole.*{value}"):
        encode(value)
    assert encode(1000.0) == encode(1000)


def test_tilt_conventions():
    wrap = c.AxisConvention()
    assert wrap.wire_from_steps(-1500) == 34500                     # outof-memory/pelco_control
    assert wrap.steps_from_wire(34500) == -1500
    assert wrap.steps_from_wire(9000) == 9000
    off = c.axis_convention({"kind": "offset", "offset": 9000})
    assert off.wire_from_steps(-9000) == 0 and off.wire_from_steps(4500) == 13500
    assert off.steps_from_wire(0) == -9000
    with pytest.raises(ValueError, match="offset"):
        off.wire_from_steps(-9001)
    with pytest.raises(ValueError, match="wrap"):
        c.axis_convention("upside-down")


def test_axis_directions():
    """-1: the unit counts the axis the other way; its wire value is that of -steps, either convention."""
    rev = c.AxisConvention(direction=-1)
    assert rev.wire_from_steps(1000) == 35000 and rev.steps_from_wire(35000) == 1000
    assert rev.wire_from_steps(-1000) == 1000 and rev.steps_from_wire(1000) == -1000
    # one widely used library sends +10 degrees tilt as what the default convention reads as -10
    assert c.AxisConvention().steps_from_wire(rev.wire_from_steps(1000)) == -1000
    # limits and the nearest-hint are mirrored too: a head with [-2000, 20000] reads 35000 as +1000...
    assert rev.steps_from_wire(35000, limits=(-2000, 20000)) == 1000
    # ... and 17000 (= -17000 counted the other way, outside) as +19000 (= wire -19000)
    assert rev.steps_from_wire(17000, limits=(-2000, 20000)) == 19000
    assert rev.steps_from_wire(17000, limits=(-20000, 20000), near=-16000) == -17000
    off = c.AxisConvention("offset", 4500, -1)
    assert off.wire_from_steps(300) == 4200 and off.steps_from_wire(4200) == 300
    assert off.sendable() == (-31499, 4500) and c.AxisConvention("offset", 4500).sendable() == (-4500, 31499)
    with pytest.raises(ValueError, match="-31499..4500"):
        off.wire_from_steps(4501)
    for bad in (0, 2, True, "-1"):
        with pytest.raises(ValueError, match="direction"):
            c.AxisConvention(direction=bad)


@given(st.integers(-17999, 17999), st.sampled_from([1, -1]), st.sampled_from(["wrap", "offset"]))
@settings(max_examples=200, deadline=None)
def test_every_convention_round_trips_within_the_limits(steps, direction, kind):
    conv = c.AxisConvention(kind, 18000, direction)
    assert conv.steps_from_wire(conv.wire_from_steps(steps), limits=(-17999, 17999)) == steps


def test_speed_curve():
    assert c.speed_from_byte(0, 10000) == 0
    assert c.speed_from_byte(c.TURBO, 10000) == 10000
    assert c.speed_from_byte(0x20, 10000) == 5000
    assert c.byte_from_speed(5000, 10000) == 0x20
    assert c.byte_from_speed(1, 10000) == 1                         # nonzero stays nonzero
    assert c.byte_from_speed(1e9, 10000) == c.TURBO
    assert c.byte_from_speed(1e9, 10000, turbo=False) == c.MAX_SPEED
    for b in range(0x41):
        assert c.byte_from_speed(c.speed_from_byte(b, 7000), 7000) == b


# -- properties -------------------------------------------------------------------------------

@settings(max_examples=300, deadline=None)
@given(st.binary(max_size=200))
def test_random_bytes_never_crash(buf):
    for decode in (c.decode_command, lambda b: c.decode_reply(b, c.query_pan(1)),
                   lambda b: c.decode_reply(b, c.stop(1))):
        rest = buf
        while rest:
            used, f = decode(rest)
            assert 0 <= used <= len(rest)
            if used == 0:
                assert f is None
                break
            rest = rest[used:]


frames = st.builds(lambda a, c1, c2, d1, d2: c.Command(a, c1, c2, d1, d2),
                   st.integers(1, 255), st.integers(0, 255), st.integers(0, 255),
                   st.integers(0, 255), st.integers(0, 255))
# Noise without 0xFF: a stray 0xFF right before a frame forges a valid checksum with
# chance 1/256 whatever the decoder does (Pelco-D has no better framing), so such noise
# can legitimately hide a frame; random bytes with 0xFF are covered by the no-crash test.
noise = st.binary(max_size=20).map(lambda b: bytes(x for x in b if x != 0xFF))


@settings(max_examples=200, deadline=None)
@given(st.lists(st.tuples(noise, frames), max_size=8), noise)
def test_frames_in_noise_are_all_found(items, tail):
    buf = b"".join(n + f.to_bytes() for n, f in items) + tail
    found = []
    while True:
        used, f = c.decode_command(buf)
        if f is not None:
            found.append(f)
        if used == 0:
            break
        buf = buf[used:]
    assert found == [f for _, f in items]


@settings(max_examples=200, deadline=None)
@given(st.lists(st.tuples(noise, st.integers(1, 255), st.integers(0, 35999)), max_size=6))
def test_position_replies_in_noise_are_all_found(items):
    buf = b"".join(n + c.position_reply(a, c.PAN_REPLY, v) for n, a, v in items)
    found = []
    while True:
        used, f = c.decode_extended_reply(buf, opcode=c.PAN_REPLY)
        if f is not None:
            found.append((f.address, f.value))
        if used == 0:
            break
        buf = buf[used:]
    assert found == [(a, v) for _, a, v in items]


@given(st.integers(-18000, 17999))
def test_pan_roundtrip_in_full_turn_limits(steps):
    assert c.pan_from_wire(c.wire_from_pan(steps), limits=(-18000, 17999)) == steps


@given(st.integers(-17999, 18000))
def test_tilt_wrap_roundtrip(steps):
    t = c.AxisConvention()
    assert t.steps_from_wire(t.wire_from_steps(steps)) == steps
