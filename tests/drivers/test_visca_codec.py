"""VISCA codec on byte strings: every example of reference/protocols.md sections 3 and 5.4, and round trips."""

import pytest
from hypothesis import given, strategies as st

from drivers.visca import codec as c


def h(s: str) -> bytes:
    return bytes.fromhex(s.replace(":", " "))


@pytest.mark.parametrize("packet, expected", [
    (c.absolute(1, 133, 0), "81 01 06 02 18 14 00 00 08 05 00 00 00 00 FF"),     # +10 deg on the EVI-D70 scale
    (c.absolute(1, -133, -2267), "81 01 06 02 18 14 0F 0F 07 0B 0F 07 02 05 FF"),   # -10 deg = FF7B, -170 = F725
    (c.relative(2, 1, -1, 1, 1), "82 01 06 03 01 01 00 00 00 01 0F 0F 0F 0F FF"),
    (c.drive(1, tilt=0x10), "81 01 06 01 01 10 03 01 FF"),                         # up: 03 01
    (c.drive(1, pan=-5, tilt=-2), "81 01 06 01 05 02 01 02 FF"),                   # left-down
    (c.drive(1, pan=0x18), "81 01 06 01 18 01 02 03 FF"),
    (c.stop(1), "81 01 06 01 18 14 03 03 FF"),
    (c.home(1), "81 01 06 04 FF"),
    (c.reset(1), "81 01 06 05 FF"),
    (c.position_inquiry(1), "81 09 06 12 FF"),
    (c.max_speed_inquiry(1), "81 09 06 11 FF"),
    (c.version_inquiry(1), "81 09 00 02 FF"),
    (c.address_set(), "88 30 01 FF"),
    (c.if_clear(), "88 01 00 01 FF"),
    (c.if_clear(3), "83 01 00 01 FF"),
    (c.cancel(1, 2), "81 22 FF"),
    (c.ack(1, 1), "90 41 FF"),
    (c.completion(1, 2), "90 52 FF"),
    (c.completion(1, 0, c.position_data(133, 0)), "90 50 00 00 08 05 00 00 00 00 FF"),
    (c.error(1, 0, c.ERR_SYNTAX), "90 60 02 FF"),
    (c.error(1, 0, c.ERR_BUFFER_FULL), "90 60 03 FF"),
    (c.error(1, 1, c.ERR_NOT_EXECUTABLE), "90 61 41 FF"),
    (c.error(2, 2, c.ERR_CANCELLED), "A0 62 04 FF"),
    (c.network_change(1), "90 38 FF"),
    (c.address_set_reply(2), "88 30 02 FF"),
])
def test_packets_match_reference_bytes(packet, expected):
    assert packet == h(expected)


def test_ip_header_matches_captures():
    # obs-ptz issue #7 (a stop over UDP, sequence 3) and misterhay issue #1 (an ACK reply, sequence 1)
    assert c.ip_packet(c.IP_COMMAND, 3, h("81 01 06 01 00 00 03 03 FF")) == \
        h("01:00:00:09:00:00:00:03:81:01:06:01:00:00:03:03:ff")
    used, msg = c.decode_ip(h("01 11 00 03 00 00 00 01 90 51 FF"))
    assert used == 11 and msg == c.IpPacket(c.IP_REPLY, 1, h("90 51 FF"))
    assert c.parse_reply(msg.payload) == c.Reply(1, "completion", 1)


def test_speed_zero_and_bad_values_are_refused_when_encoding():
    with pytest.raises(ValueError, match="pan speed"):
        c.absolute(1, 0, 0, 0, 1)
    with pytest.raises(ValueError, match="tilt speed"):
        c.absolute(1, 0, 0, 1, 0x15)
    with pytest.raises(ValueError, match="camera address"):
        c.home(8)
    with pytest.raises(ValueError, match="position"):
        c.absolute(1, 0x8000, 0)


def test_parse_command_refuses_what_a_camera_refuses():
    with pytest.raises(c.ViscaSyntaxError) as e:
        c.parse_command(h("81 01 06 01 13 00 02 03 FF"))           # the BRC-300 of obs-ptz #40: tilt speed 0
    assert e.value.code == c.ERR_SYNTAX and "tilt speed" in str(e.value)
    with pytest.raises(c.ViscaSyntaxError) as e:
        c.parse_command(h("81 01 06 02 18 14 00 00 10 05 00 00 00 00 FF"))   # 0x10 is not a nibble
    assert e.value.code == c.ERR_SYNTAX
    with pytest.raises(c.ViscaSyntaxError) as e:
        c.parse_command(bytes([0x81] + [0x01] * 16 + [0xFF]))
    assert e.value.code == c.ERR_LENGTH
    with pytest.raises(c.ViscaSyntaxError):
        c.parse_command(h("81 01 04 07 02 FF"))                       # zoom: not this camera's


@given(st.integers(-0x8000, 0x7FFF))
def test_nibbles_round_trip_signed(v):
    n = c.nibbles(v)
    assert all(b <= 0x0F for b in n)
    assert c.from_nibbles(n) == v


@given(st.integers(1, 7), st.integers(-0x8000, 0x7FFF), st.integers(-0x8000, 0x7FFF),
       st.integers(1, c.PAN_SPEED_MAX), st.integers(1, c.TILT_SPEED_MAX), st.booleans())
def test_moves_round_trip(address, pan, tilt, vv, ww, rel):
    packet = (c.relative if rel else c.absolute)(address, pan, tilt, vv, ww)
    assert c.decode(packet) == (len(packet), packet)
    cmd = c.parse_command(packet)
    assert (cmd.address, cmd.kind, cmd.pan, cmd.tilt, cmd.pan_speed, cmd.tilt_speed) == \
        (address, "relative" if rel else "absolute", pan, tilt, vv, ww)


@given(st.integers(1, 7), st.integers(-0x18, 0x18), st.integers(-0x14, 0x14))
def test_drive_round_trip(address, pan, tilt):
    cmd = c.parse_command(c.drive(address, pan, tilt))
    assert cmd.kind == "drive" and (cmd.pan, cmd.tilt) == ((pan > 0) - (pan < 0), (tilt > 0) - (tilt < 0))
    assert cmd.pan_speed == (abs(pan) or 1) and cmd.tilt_speed == (abs(tilt) or 1)


@given(st.integers(1, 7), st.integers(-0x8000, 0x7FFF), st.integers(-0x8000, 0x7FFF))
def test_position_reply_round_trip(address, pan, tilt):
    used, r = c.decode_reply(c.completion(address, 0, c.position_data(pan, tilt)))
    assert r.sender == address and c.position_from(r) == (pan, tilt)


replies = st.one_of(
    st.builds(c.ack, st.integers(1, 7), st.sampled_from(c.SOCKETS)),
    st.builds(c.completion, st.integers(1, 7), st.sampled_from(c.SOCKETS)),
    st.builds(lambda a, p, t: c.completion(a, 0, c.position_data(p, t)), st.integers(1, 7),
              st.integers(-0x8000, 0x7FFF), st.integers(-0x8000, 0x7FFF)),
    st.builds(c.error, st.integers(1, 7), st.sampled_from((0, 1, 2)), st.sampled_from(sorted(c.ERROR_NAMES))),
    st.builds(c.network_change, st.integers(1, 7)),
)


@given(st.lists(st.tuples(st.binary(max_size=6).map(lambda b: bytes(x & 0x7F for x in b)), replies), max_size=8))
def test_replies_are_found_in_noise(chunks):
    """Bytes without a header bit between packets are skipped; every reply comes out whole, in order."""
    stream = b"".join(noise + reply for noise, reply in chunks)
    found, buf = [], bytearray(stream)
    while True:
        used, r = c.decode_reply(buf)
        if not used:
            break
        del buf[:used]
        if r is not None:
            found.append(r)
    assert found == [c.parse_reply(reply) for _, reply in chunks]
    assert not buf


@given(st.binary(max_size=64))
def test_random_bytes_never_crash_the_decoders(data):
    buf = bytearray(data)
    while True:
        used, packet = c.decode(buf)
        if not used:
            break
        del buf[:used]
        if packet is not None:
            c.parse_reply(packet)
            try:
                c.parse_command(packet)
            except c.ViscaSyntaxError:
                pass
    ipbuf = bytearray(data)
    while c.decode_ip(ipbuf)[0]:
        del ipbuf[:c.decode_ip(ipbuf)[0]]


def test_a_packet_cut_short_resyncs_at_the_next_header():
    used, packet = c.decode(h("90 41 90 51 FF"))          # the FF of the ACK was lost on the line
    assert (used, packet) == (2, None)
    assert c.decode(h("90 51 FF")) == (3, h("90 51 FF"))


@given(st.sampled_from(c.IP_TYPES), st.integers(0, c.SEQ_MOD - 1), st.binary(min_size=1, max_size=16))
def test_ip_round_trip(kind, seq, payload):
    data = c.ip_packet(kind, seq, payload)
    assert c.decode_ip(data + b"\x01") == (len(data), c.IpPacket(kind, seq, payload))
    assert c.decode_ip(data[:-1]) == (0, None)
