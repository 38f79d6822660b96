"""FLIR PTU codec on byte strings: every reply form the sources show, chunking, noise, properties."""

import pytest
from hypothesis import given, settings, strategies as st

from drivers.flir_ptu import codec
from drivers.flir_ptu.codec import Async, Banner, Error, Ok, decode, decode_all, encode, parse_command


# --------------------------------------------------------------------------- encode
@pytest.mark.parametrize("args, wire", [
    (("PP", 1000), b"PP1000 "), (("tp",), b"TP "), (("PO", -50), b"PO-50 "), (("PS",), b"PS "),
    (("A",), b"A "), (("H",), b"H "), (("ps", 1000.0), b"PS1000 "), (("pnu", -27067), b"PNU-27067 "),
    (("ed",), b"ED "), (("FT",), b"FT "),
])
def test_encode_is_exact(args, wire):
    assert encode(*args) == wire


@pytest.mark.parametrize("bad", [("P P",), ("",), ("PP", "1 2"), ("PP", float("nan")), ("PP", True), ("PP", object())])
def test_encode_refuses_what_the_unit_would_misread(bad):
    with pytest.raises((ValueError, TypeError)):
        encode(*bad)


@pytest.mark.parametrize("args", [("PP", 1000.7), ("TP", -0.5), ("PS", 1e-3), ("PO", 12.25)])
def test_encode_refuses_a_fractional_argument_naming_it(args):
    """``PP1000.7 `` would go out and the unit refuse it: every FLIR argument is a whole number."""
    from drivers.errors import ConfigError
    with pytest.raises(ConfigError, match=rf"{args[0]}.*{args[1]!r}") as e:
        encode(*args)
    assert e.value.key == args[0]


# --------------------------------------------------------------------------- decode: reply forms
def one(buf, final=False):
    frames, rest = decode_all(buf, final)
    assert rest == b"", rest
    assert len(frames) == 1, frames
    return frames[0]


@pytest.mark.parametrize("wire, value, number", [
    (b"*\r\n", None, None),
    (b"* 0\r\n", "0", 0),
    (b"* -500\r\n", "-500", -500),
    (b"PP * 22\r\n", "22", 22),                                          # echo on, terse (D46 4.5.3)
    (b"PP * Current Pan position is 1000\r\n", "Current Pan position is 1000", 1000),
    (b"PP * Current pan position is 0\r\n", "Current pan position is 0", 0),
    (b"PO * Target Pan position is -500\r\n", "Target Pan position is -500", -500),
    (b"PR * 185.1428 seconds arc per Pan position\r\n", None, 185.1428),
    (b"PR * 92.5714 seconds arc per position\r\n", None, 92.5714),
    (b"\n* 23.142857\r\n", "23.142857", 23.142857),                     # Panthyr over TCP: leading LF
    (b"TN * Minimum Tilt position is -907\r\n", None, -907),
    (b"PU * Maximum Pan speed is 2902 positions/sec\r\n", None, 2902),  # number is not the last token
    (b"PA * Pan acceleration is 2000 positions/sec^2\r\n", None, 2000),  # ... nor the 2 of sec^2
    (b"PB * Current Pan base speed is 1000 positions/sec\r\n", None, 1000),
    (b"* 22\r", "22", 22),                                               # D46: CR only
    (b"* 22\n", "22", 22),                                               # LF only
    (b"L * Limit bounds are ENABLED (soft limits enabled)\r\n", None, None),
    (b"E * Echoing ON\r\n", "Echoing ON", None),
    (b"* Echoing OFF\r\n", "Echoing OFF", None),
    (b"F * ASCII terse mode\r\n", "ASCII terse mode", None),
    (b"* 13.2,99,97,104\r\n", "13.2,99,97,104", 104),
    (b"U * Unit ID is 0\r\n", None, 0),
])
def test_ok_replies(wire, value, number):
    f = one(wire)
    assert isinstance(f, Ok)
    if value is not None:
        assert f.value == value
    assert f.number == (None if number is None else pytest.approx(number))


def test_echo_is_kept_apart_from_the_value():
    f = one(b"PP1000 *\r\n")
    assert f == Ok(None, None, "*", "PP1000")


def test_version_reply_has_no_misread_number():
    f = one(b"V * Pan-Tilt Controller v2.12.1d1(C14/E), (C)2003 Directed Perception, Inc., All Rights Reserved\r\n")
    assert isinstance(f, Ok) and "v2.12.1d1" in f.value and f.number == 2003


@pytest.mark.parametrize("wire, kind, axis, limit", [
    (b"PP3200 ! Maximum allowable Pan position is 3090\r\n", "max_position", "pan", 3090),
    (b"! Minimum allowable Tilt position is -907\r\n", "min_position", "tilt", -907),
    (b"tp-1900 ! Minimum allowable Tilt position is -903\r\n", "min_position", "tilt", -903),
    (b"PS3300 ! Pan speed cannot exceed 2902 positions/sec\r\n", "speed", "pan", 2902),
    (b"TS5000 ! Tilt speed cannot exceed 4002 pos/sec\r\n", "speed", "tilt", 4002),
    (b"PL20 ! Motor speed cannot be less than 31 pos/sec\r\n", "speed", None, 31),
    (b"! Illegal Command Entered\r\n", "illegal_command", None, None),
    (b"! Illegal Position Argument\r", "illegal_argument", None, None),
    (b"! Value out of range\r\n", "illegal_argument", None, None),
    (b"! Something new\r\n", "other", None, None),
])
def test_error_replies_are_classified(wire, kind, axis, limit):
    f = one(wire)
    assert isinstance(f, Error)
    assert (f.kind, f.axis) == (kind, axis)
    assert f.limit == (None if limit is None else pytest.approx(limit))
    assert not f.message.startswith("!") and f.message == f.message.strip()


def test_reset_reply_is_four_async_codes_then_ok():
    frames, rest = decode_all(b"!T!T!P!P*\r\n")
    assert frames == [Async("!T"), Async("!T"), Async("!P"), Async("!P"), Ok(None, None, "*")]
    assert rest == b""
    assert [f.axis for f in frames[:4]] == ["tilt", "tilt", "pan", "pan"]


def test_bare_star_without_line_end_needs_final():
    # the ROS driver reads exactly the 9 bytes "!T!T!P!P*": a unit may never send the CR
    frames, rest = decode_all(b"!T!T!P!P*")
    assert len(frames) == 4 and rest == b"*"
    assert decode(rest) == (0, None)
    assert decode(rest, final=True) == (1, Ok(None, None, "*"))


def test_e_series_axis_reset():
    frames, _ = decode_all(b"\n!T!T*\r\n")
    assert frames == [Async("!T"), Async("!T"), Ok(None, None, "*")]


def test_async_codes_mid_line_are_cut_out_and_reported():
    f = one(b"PP * Current Pan!P position is 1000\r\n")
    assert isinstance(f, Ok) and f.number == 1000 and f.asyncs == ("!P",)
    f = one(b"! Maximum allowable!T Pan position is 3090\r\n")
    assert isinstance(f, Error) and f.kind == "max_position" and f.asyncs == ("!T",)


def test_async_before_reply_and_cable_and_trigger_codes():
    frames, _ = decode_all(b"!D#P$T* 5\r\n")
    assert frames == [Async("!D"), Async("#P"), Async("$T"), Ok("5", 5.0, "* 5")]


def test_banner_then_reply():
    wire = (b"PAN-TILT CONTROLLER v2.12.1d1(C14/E), (C)2003 Directed Perception, Inc., All Rights Reserved\r\n"
            b"Initializing...\r\n* 0\r\n")
    frames, rest = decode_all(wire)
    assert [type(f) for f in frames] == [Banner, Banner, Ok] and rest == b""
    assert frames[1].text == "Initializing..." and frames[2].number == 0


def test_unsolicited_text_line_is_skipped():
    # flir_ptu issue #22: a stray "independent (default) speed control mode" line
    frames, _ = decode_all(b"independent (default) speed control mode\r\n* 42\r\n")
    assert frames == [Ok("42", 42.0, "* 42")]


def test_garbage_then_resync():
    frames, rest = decode_all(b"\x00\xff\x13 junk \xfe\r\n\x07*\r\nTP * -12\r\n")
    assert [f.number for f in frames] == [None, -12]
    assert rest == b""


@pytest.mark.parametrize("wire", [
    b"PP * Current Pan position is 1000\r\n", b"!T!T!P!P*\r\n", b"! Maximum allowable Pan position is 3090\r\n",
    b"\n* 23.142857\r\n", b"Initializing...\r\n* 1\r\n",
])
def test_split_across_chunks_decodes_the_same(wire):
    whole, _ = decode_all(wire)
    for cut in range(1, len(wire)):
        frames, buf = [], b""
        for chunk in (wire[:cut], wire[cut:]):
            buf += chunk
            got, buf = decode_all(buf)
            frames += got
        assert frames == whole or _same_but_echo(frames, whole), (cut, frames, whole)


def _same_but_echo(a, b):
    # a cut inside the echo may make part of it look like a line of its own: only echo may differ
    strip = lambda fs: [f.__class__(**{**f.__dict__, "echo": ""}) if hasattr(f, "echo") else f for f in fs]
    return strip(a) == strip(b)


def test_incomplete_reply_waits_for_more():
    assert decode(b"* Current Pan posi") == (0, None)
    assert decode(b"PP ") == (0, None)
    assert decode(b"!") == (0, None)


def test_overlong_line_is_dropped():
    used, f = decode(b"x" * (codec.MAX_LINE + 10))
    assert used == codec.MAX_LINE + 10 and f is None


# --------------------------------------------------------------------------- unit side: tokenizer and parser
def test_tokenizer_splits_on_space_cr_lf_and_ignores_empty_tokens():
    tk = codec.Tokenizer()
    toks = tk.feed(b"pp1000  tp\r\n\rPO-5")
    assert [(t.raw, t.delim) for t in toks] == [(b"pp1000", b" "), (b"tp", b"\r")]
    assert tk.pending == b"PO-5"
    assert [(t.raw, t.delim) for t in tk.feed(b"0\n")] == [(b"PO-50", b"\n")]


def test_tokenizer_bounds_a_runaway_token():
    tk = codec.Tokenizer(max_len=8)
    toks = tk.feed(b"A" * 1000 + b" ")
    assert len(toks) == 1 and len(toks[0].raw) <= 9 and parse_command(toks[0].raw).name == "A"
    assert parse_command(toks[0].raw).argument is not None     # so the firmware calls it illegal


@pytest.mark.parametrize("token, name, axis, arg", [
    ("pp1000", "PP", "pan", "1000"), ("TP", "TP", "tilt", None), ("po-50", "PO", "pan", "-50"),
    ("PNU-27067", "PNU", "pan", "-27067"), ("txu9333", "TXU", "tilt", "9333"), ("PS", "PS", "pan", None),
    ("ts+100", "TS", "tilt", "+100"), ("PHL", "PH", "pan", "L"), ("tm", "TM", "tilt", None),
    ("A", "A", None, None), ("le", "LE", None, None), ("L", "L", None, None), ("CV", "CV", None, None),
    ("HP", "HP", None, None), ("RT", "RT", None, None), ("R", "R", None, None), ("ed", "ED", None, None),
    ("FT", "FT", None, None), ("U5", "U", None, "5"), ("_3", "_", None, "3"), ("PPabc", "PP", "pan", "ABC"),
    ("wpf", "W", None, "PF"), ("PCE", "PCE", None, None),
])
def test_parse_command(token, name, axis, arg):
    c = parse_command(token)
    assert (c.name, c.axis, c.argument) == (name, axis, arg)
    assert c.is_query == (arg is None)


@pytest.mark.parametrize("token", ["", "QQ", "Z1", "?", "PHX"])
def test_parse_command_unknown(token):
    assert parse_command(token) is None


def test_encoded_commands_parse_back():
    for name, arg in [("PP", 1000), ("TO", -5), ("PS", 2000), ("TA", 3000), ("PXU", 10), ("A", None), ("CI", None)]:
        toks = codec.Tokenizer().feed(encode(name, arg))
        c = parse_command(toks[0].raw)
        assert c.name == name and codec.parse_int(c.argument) == arg


def test_shared_error_texts_decode_to_their_kind():
    cases = [(codec.max_position_error("pan", 3090), "max_position", "pan", 3090),
             (codec.min_position_error("tilt", -907), "min_position", "tilt", -907),
             (codec.max_speed_error("pan", 2902), "speed", "pan", 2902),
             (codec.min_speed_error(31), "speed", None, 31),
             (codec.ILLEGAL_COMMAND, "illegal_command", None, None),
             (codec.illegal_argument_error("Position"), "illegal_argument", None, None)]
    for text, kind, axis, limit in cases:
        f = one(codec.error_line(text))
        assert (f.message, f.kind, f.axis, f.limit) == (text, kind, axis, limit)


# --------------------------------------------------------------------------- properties
@settings(max_examples=400, deadline=None)
@given(st.binary(max_size=300), st.booleans())
def test_random_bytes_never_raise_and_always_progress_or_wait(buf, final):
    while buf:
        used, frame = decode(buf, final)
        assert 0 <= used <= len(buf)
        if used == 0:
            assert frame is None and not final
            break
        assert frame is None or isinstance(frame, (Ok, Error, Async, Banner))
        buf = buf[used:]


_values = st.one_of(st.integers(-100000, 100000).map(str), st.sampled_from(["", "Current Pan position is -3",
                    "Maximum Pan speed is 2902 positions/sec", "185.1428 seconds arc per position"]))
_ok_frames = st.tuples(st.sampled_from(["", "PP ", "TP ", "PO1 "]), _values).map(
    lambda t: ("ok", t[1], (t[0] + ("* " + t[1] if t[1] else "*") + "\r\n").encode()))
_err_frames = st.sampled_from([codec.max_position_error("pan", 3090), codec.min_speed_error(31),
                               codec.ILLEGAL_COMMAND]).map(lambda m: ("err", m, codec.error_line(m)))
_async_frames = st.sampled_from(["!P", "!T", "!D"]).map(lambda c: ("async", c, c.encode()))
# noise that can't imitate a frame (no * ! # $) and ends its own line, as line noise between replies does
_noise = st.binary(max_size=20).map(lambda b: bytes(c for c in b if c not in b"*!#$\r\n") + b"\r\n")


@settings(max_examples=300, deadline=None)
@given(st.lists(st.tuples(st.one_of(_ok_frames, _err_frames, _async_frames), st.booleans(), _noise), max_size=12),
       st.integers(1, 7))
def test_valid_frames_with_noise_decode_back(items, chunk):
    wire, want = b"", []
    for (kind, payload, raw), noisy, noise in items:
        if noisy:
            wire += noise
        wire += raw
        want.append((kind, payload))
    got, buf = [], b""
    for i in range(0, len(wire), chunk):           # arrive in small chunks
        buf += wire[i:i + chunk]
        frames, buf = decode_all(buf)
        got += frames
    assert buf == b""
    got = [f for f in got if not isinstance(f, Banner)]
    assert len(got) == len(want)
    for f, (kind, payload) in zip(got, want):
        if kind == "ok":
            assert isinstance(f, Ok) and (f.value or "") == payload
        elif kind == "err":
            assert isinstance(f, Error) and f.message == payload
        else:
            assert f == Async(payload)
