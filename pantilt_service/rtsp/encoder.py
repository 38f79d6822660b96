"""One H.264 encoder per head, shared by every RTSP client of that head.

:class:`HeadEncoder` watches the head's one camera reader (``camera_feed.CameraFeed``) while anyone
plays the stream, encodes and packetises each frame once (PyAV's libx264: ``ultrafast``/``zerolatency``, baseline
profile, no B-frames, so a frame leaves the encoder as it goes in), and hands the same access unit
to every subscriber. A keyframe (IDR, with the parameter sets before it) comes every ``keyframe_s``
seconds of frame time, and at once when a client joins, so nobody waits a GOP for a picture.

An access unit carries its frame's capture time (``Frame.started``, monotonic seconds), which the
sessions turn into 90 kHz RTP timestamps: the gaps between timestamps are the gaps between exposures.
The encoding runs on a thread of its own (``executor``), off the door's event loop.
"""

from __future__ import annotations

import asyncio
import base64
import logging
import time
from dataclasses import dataclass
from fractions import Fraction

import numpy as np

from drivers.errors import UnavailableError

from .rtp import CLOCK_HZ, nal_type, payloads, split_annexb

log = logging.getLogger("pantilt.rtsp")

IDLE_S = 2.0             # the encoder outlives its last client by this long (a client reconnecting)
FIRST_FRAME_S = 10.0     # how long DESCRIBE waits for the camera's first image
NOMINAL_FPS = 25         # the camera feed's ceiling; the rate control's guess, timestamps rule
SPS, PPS, IDR = 7, 8, 5


@dataclass(frozen=True)
class AccessUnit:
    """One encoded frame: its NAL units, whether it starts a GOP, and when its exposure began; its RTP
    payloads, cut once for every session."""
    nals: tuple[bytes, ...]
    keyframe: bool
    started: float
    payloads: tuple[bytes, ...] = ()

    @property
    def rtp_time(self) -> int:
        """The frame's capture time on the 90 kHz clock (a session adds its own random offset)."""
        return int(round(self.started * CLOCK_HZ))


@dataclass(frozen=True)
class StreamInfo:
    width: int
    height: int
    sps: bytes
    pps: bytes

    @property
    def profile_level_id(self) -> str:
        return self.sps[1:4].hex()

    @property
    def sprop_parameter_sets(self) -> str:
        return f"{base64.b64encode(self.sps).decode()},{base64.b64encode(self.pps).decode()}"


def _codec(width: int, height: int, bitrate_kbps: int):
    import av
    codec = av.CodecContext.create("libx264", "w")
    codec.width, codec.height, codec.pix_fmt = width, height, "yuv420p"
    codec.time_base = Fraction(1, CLOCK_HZ)
    codec.framerate = Fraction(NOMINAL_FPS)
    codec.bit_rate = bitrate_kbps * 1000
    # keyframes are forced by frame time (below), not counted; repeat-headers puts SPS/PPS before each IDR,
    # so a client that joins (or lost packets) can start at any keyframe
    codec.options = {"preset": "ultrafast", "tune": "zerolatency", "profile": "baseline", "threads": "1",
                     "x264-params": "keyint=infinite:scenecut=0:repeat-headers=1:bframes=0:"
                                    f"vbv-maxrate={bitrate_kbps}:vbv-bufsize={bitrate_kbps}"}
    codec.open()
    return codec


class HeadEncoder:
    """``HeadEncoder(feed, bitrate_kbps=..., keyframe_s=..., executor=...)``, used on one event loop."""

    def __init__(self, feed, *, bitrate_kbps: int, keyframe_s: float, executor, idle_s: float = IDLE_S):
        self.feed, self.bitrate_kbps, self.keyframe_s = feed, bitrate_kbps, keyframe_s
        self.executor, self.idle_s = executor, idle_s
        self.info: StreamInfo | None = None
        self.subscribers: set = set()
        self.frames = 0               # frames encoded (once each, whatever the number of clients)
        self.encode_s = 0.0           # thread time spent encoding them
        self._codec = None
        self._size: tuple[int, int] | None = None
        self._last_key: float = -1e18
        self._want_key = True
        self._task: asyncio.Task | None = None
        self._info_ready: asyncio.Event | None = None
        self._idle_since: float | None = None

    # -- what sessions call -----------------------------------------------------------------------
    async def stream_info(self, timeout: float = FIRST_FRAME_S) -> StreamInfo:
        """The picture size and parameter sets (for DESCRIBE's SDP): the first keyframe's, waited for."""
        self._ensure_running()
        if self.info is None:
            try:
                await asyncio.wait_for(self._info_ready.wait(), timeout)
            except asyncio.TimeoutError:
                raise UnavailableError(f"camera of head {self.feed.name} gave no image within {timeout:g} s") from None
        if self.info is None:
            raise UnavailableError(f"camera of head {self.feed.name}: no image to encode")
        return self.info

    def subscribe(self, sink) -> None:
        """``sink.deliver(au)`` is called on this loop for every access unit from now on."""
        self.subscribers.add(sink)
        self._want_key = True      # the newcomer's first picture without waiting for the GOP
        self._ensure_running()

    def unsubscribe(self, sink) -> None:
        self.subscribers.discard(sink)

    def request_keyframe(self) -> None:
        """A subscriber dropped frames (a slow client): the next frame is a keyframe."""
        self._want_key = True

    def health(self) -> dict:
        return {"clients": len(self.subscribers), "frames": self.frames, "encode_s": round(self.encode_s, 3),
                "running": self._task is not None and not self._task.done(),
                "size": None if self.info is None else [self.info.width, self.info.height]}

    async def close(self) -> None:
        task = self._task
        if task is not None:
            task.cancel()
            try:
                await task
            except (asyncio.CancelledError, Exception):
                pass

    # -- the loop ---------------------------------------------------------------------------------
    def _ensure_running(self) -> None:
        self._idle_since = None
        if self._task is None or self._task.done():
            if self._info_ready is None or self.info is None:
                self._info_ready = asyncio.Event()   # set by the run once the first keyframe is out (or fails)
            self._task = asyncio.get_running_loop().create_task(self._run(), name=f"rtsp-encoder:{self.feed.name}")

    async def _run(self) -> None:
        loop = asyncio.get_running_loop()
        last_seq = 0
        try:
            with self.feed.watching():
                while True:
                    if not self.subscribers:
                        now = time.monotonic()
                        self._idle_since = self._idle_since or now
                        # kept warm while a DESCRIBE's client comes to PLAY, and a moment after the last left
                        if now - self._idle_since > self.idle_s and self.info is not None:
                            return
                    else:
                        self._idle_since = None
                    try:
                        frame = await self.feed.frame(after_seq=last_seq, timeout=FIRST_FRAME_S)
                    except UnavailableError as e:
                        log.info("rtsp: head %s: %s", self.feed.name, e)
                        if self.info is None:
                            self._info_ready.set()    # DESCRIBE answers 503 now rather than waiting on
                            return
                        continue
                    last_seq = frame.seq
                    if frame.image is None:
                        continue
                    au = await loop.run_in_executor(self.executor, self._encode, frame)
                    if self.info is not None:
                        self._info_ready.set()
                    if au is None:
                        continue
                    for sink in list(self.subscribers):
                        try:
                            sink.deliver(au)
                        except Exception:   # one broken session must not stop the others' video
                            log.exception("rtsp: delivering to a session of head %s", self.feed.name)
                            self.subscribers.discard(sink)
        finally:
            self._codec = None

    def _encode(self, frame) -> AccessUnit | None:
        """On the encoder's thread: one frame in, its access unit out (None while the encoder fills)."""
        import av
        t0 = time.thread_time()
        img = frame.image
        if img.ndim == 2:
            img = np.repeat(img[:, :, None], 3, axis=2)
        h, w = img.shape[:2]
        w2, h2 = w - w % 2, h - h % 2      # 4:2:0 wants even sizes
        if (w2, h2) != self._size or self._codec is None:
            self._codec, self._size, self._want_key = _codec(w2, h2, self.bitrate_kbps), (w2, h2), True
        img = np.ascontiguousarray(img[:h2, :w2])
        vf = av.VideoFrame.from_ndarray(img, format="bgr24").reformat(format="yuv420p")
        vf.pts = int(round(frame.started * CLOCK_HZ))
        if self._want_key or frame.started - self._last_key >= self.keyframe_s:
            vf.pict_type = av.video.frame.PictureType.I
            self._want_key = False
        data = b"".join(bytes(p) for p in self._codec.encode(vf))
        self.encode_s += time.thread_time() - t0
        self.frames += 1
        if not data:
            return None
        nals = tuple(split_annexb(data))
        key = any(nal_type(n) == IDR for n in nals)
        if key:
            self._last_key = frame.started
            sps = next((n for n in nals if nal_type(n) == SPS), None)
            pps = next((n for n in nals if nal_type(n) == PPS), None)
            if sps is not None and pps is not None:
                info = StreamInfo(w2, h2, sps, pps)
                if info != self.info:
                    self.info = info
        return AccessUnit(nals, key, frame.started, payloads(nals))
