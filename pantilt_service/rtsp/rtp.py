"""RTP for H.264 (RFC 3550 headers, RFC 6184 payloads): NAL units out of Annex B, into packets.

Packetisation mode 1 without aggregation: a NAL unit that fits the payload size goes as it is
(single NAL unit packet), a larger one as FU-A fragments. The marker bit is set on the last packet
of an access unit (one frame), where a decoder may show it.

FFmpeg's RTSP client (NVRs, Frigate, Home Assistant, ffplay) ignores the marker bit: its H.264
parser finds a frame's end where the next access unit begins, so a frame waits there one frame
interval for the next. Ending each unit with the next one's access unit delimiter, sent early, takes
that wait away (measured: 102 -> 70 ms glass-to-glass), but FFmpeg then stamps every frame with the
time of the packet that carried its first byte, the previous frame's: its timestamps lag by a
frame. Exact timestamps were kept (docs/video.md).

The payloads are cut once per frame (:func:`payloads`, on the encoder's thread) and shared by every
session; a session only puts its own 12-byte header (:func:`header`) before each.
"""

from __future__ import annotations

import struct

PAYLOAD_TYPE = 96
CLOCK_HZ = 90_000
MAX_PAYLOAD = 1400        # an RTP packet within a 1500-byte Ethernet frame, with IP/UDP/RTP headers
FU_A = 28


def split_annexb(data: bytes) -> list[bytes]:
    """The NAL units of an Annex B byte stream (start codes 00 00 01 / 00 00 00 01 removed)."""
    out, i, n = [], 0, len(data)
    starts = []
    while True:
        j = data.find(b"\x00\x00\x01", i)
        if j < 0:
            break
        starts.append(j + 3)
        i = j + 3
    for k, s in enumerate(starts):
        end = starts[k + 1] - 3 if k + 1 < len(starts) else n
        nal = data[s:end]
        # a 4-byte start code leaves a zero behind the previous unit (trailing zeros are never NAL data)
        nal = nal.rstrip(b"\x00") if k + 1 < len(starts) else nal
        if nal:
            out.append(nal)
    return out


def nal_type(nal: bytes) -> int:
    return nal[0] & 0x1F


def payloads(nals, max_payload: int = MAX_PAYLOAD) -> tuple[bytes, ...]:
    """RTP payloads for one access unit's NAL units, in order."""
    out = []
    for nal in nals:
        if len(nal) <= max_payload:
            out.append(nal)
            continue
        indicator = (nal[0] & 0xE0) | FU_A
        kind = nal[0] & 0x1F
        body, step = nal[1:], max_payload - 2
        for pos in range(0, len(body), step):
            start, end = pos == 0, pos + step >= len(body)
            header = (0x80 if start else 0) | (0x40 if end else 0) | kind
            out.append(bytes((indicator, header)) + body[pos:pos + step])
    return tuple(out)


def header(*, seq: int, timestamp: int, ssrc: int, marker: bool) -> bytes:
    """An RTP header: version 2, no padding, extension or CSRCs."""
    return _HEADER.pack(0x80, (0x80 if marker else 0) | PAYLOAD_TYPE, seq & 0xFFFF, timestamp & 0xFFFFFFFF, ssrc)


def packet(payload: bytes, *, seq: int, timestamp: int, ssrc: int, marker: bool) -> bytes:
    return header(seq=seq, timestamp=timestamp, ssrc=ssrc, marker=marker) + payload


_HEADER = struct.Struct("!BBHII")
HEADER_BYTES = _HEADER.size


def sender_report(*, ssrc: int, ntp_s: float, timestamp: int, packets: int, octets: int) -> bytes:
    """An RTCP SR (RFC 3550 6.4.1) without report blocks: ties an RTP timestamp to wall-clock time."""
    secs = int(ntp_s) + 2_208_988_800
    frac = int((ntp_s % 1.0) * (1 << 32)) & 0xFFFFFFFF
    return struct.pack("!BBHIIIIII", 0x80, 200, 6, ssrc, secs & 0xFFFFFFFF, frac, timestamp & 0xFFFFFFFF,
                       packets & 0xFFFFFFFF, octets & 0xFFFFFFFF)
